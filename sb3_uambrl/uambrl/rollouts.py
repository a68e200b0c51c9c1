"""Virtual interaction with the ensemble (Table I, lines 7-12).

A batch of rollouts starts from real states; at every step all members predict in one call,
the uncertainty sigma^2 (eq. 16, or the error model's prediction; calibrated) is measured, and each rollout takes the next state from one
uniformly drawn member (Table I line 11), sampled around its mean with the fixed variance of
eqs. (2-3). A rollout ends at its horizon k* (eq. 18, from the start state), at the first step
whose sigma^2 exceeds the threshold (the conclusion's "truncates the prediction when encountering
high uncertainty"), at a predicted terminal state (drawn with the learned probability), or at a
non-finite prediction, which is dropped.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any, NamedTuple, cast

import numpy as np
import torch as th

from sb3_uambrl.models.ensemble_training import select_rows
from sb3_uambrl.uambrl.horizon import Truncation

if TYPE_CHECKING:
    pass

#: ``(obs, action, next_obs) -> (B,) bool``; one whose ``reads_rollout_start`` is True is also given the
#: rollout's real start states and the steps since them (``start=``, ``steps=``, :func:`sample_transition`)
TerminationFn = Callable[..., th.Tensor]
#: a reward term the model does not predict, computed from the virtual next state (the NGU novelty, eq. 26)
RewardTermFn = Callable[[Any], th.Tensor]


class Rollouts(NamedTuple):
    """Virtual transitions (rows of all rollouts, all steps) and what truncated them."""

    observations: th.Tensor | dict[str, th.Tensor]
    actions: th.Tensor
    next_observations: th.Tensor | dict[str, th.Tensor]
    rewards: th.Tensor
    dones: th.Tensor
    start_horizons: np.ndarray  # k* per rollout (eq. 18)
    start_sigma2: np.ndarray  # sigma^2 at the start state per rollout
    lengths: np.ndarray  # steps actually stored per rollout
    n_uncertain: int  # rollouts cut by the per-step threshold
    n_nonfinite: int  # predictions dropped because they were NaN/inf
    n_terminal: int  # rollouts ended at a predicted terminal state
    reward_terms: th.Tensor | None = None  # the stored rows' ``reward_term`` (part of ``rewards``); None without one


Observation = th.Tensor | dict[str, th.Tensor]
#: ``(model, start, observations, next_observations, steps) -> next_observations``: a virtual frame rule
#: (``virtual_image``); ``start`` is the rollout's real start, ``steps`` steps before ``next_observations``.
#: Its ``termination_reads_them`` says whether ``termination_fn`` reads its frames or the decoder's.
FrameRule = Callable[[Any, Observation, Observation, Observation, int], Observation]


class HeldFrames:
    """``virtual_image="held"`` (ours): the next frames are the current ones (:meth:`hold_frames` of the
    image ensemble), the vector keys predicted; the termination rule reads the decoder's frame."""

    termination_reads_them = False

    def __call__(
        self, model, start: Observation, observations: Observation, next_observations: Observation, steps: int
    ) -> Observation:
        return model.hold_frames(observations, next_observations)


def finite_rows(*fields: Observation) -> th.Tensor:
    """Rows (leading dimension) whose values are finite in every field (a tensor or a dict of them);
    integer fields (uint8 images) are finite by type and are not scanned."""
    values = [v for f in fields for v in (f.values() if isinstance(f, dict) else [f])]
    finite = th.ones(len(values[0]), dtype=th.bool, device=values[0].device)
    for value in values:
        if value.is_floating_point():
            finite &= th.isfinite(value).reshape(len(value), -1).all(dim=1)
    return finite


def clip_observations(observations: Observation, bounds: tuple[Observation, Observation] | None) -> Observation:
    if bounds is None:
        return observations
    low, high = cast("tuple[Any, Any]", bounds)  # dicts of the Box keys for a Dict observation
    if isinstance(observations, dict):  # the Box keys (discrete ones have no bounds to clip to)
        return {
            key: th.maximum(th.minimum(value, high[key]), low[key]) if key in low else value
            for key, value in observations.items()
        }
    return th.maximum(th.minimum(observations, high), low)


def _concatenate(parts: list[Any]) -> Observation:  # all tensors, or all dicts of them
    if isinstance(parts[0], dict):
        return {key: th.cat([part[key] for part in parts]) for key in parts[0]}
    return th.cat(parts)


class SampledStep(NamedTuple):
    """One virtual step of every row, its parts kept apart (:func:`sample_step`)."""

    next_observations: Observation  # clipped to the observation bounds
    rewards: th.Tensor  # the reward of a continuing step
    terminal_rewards: th.Tensor | None  # the reward of a terminal step, where the model predicts one
    dones: th.Tensor  # terminal flags
    finite: th.Tensor  # rows whose next observation, reward and action are finite


@th.no_grad()
def sample_step(
    model,
    prediction,
    observations: Observation,
    actions: th.Tensor,
    noise_std: float,
    observation_bounds: tuple[Observation, Observation] | None = None,
    termination_fn: TerminationFn | None = None,
    frames: Callable[[Observation], Observation] | None = None,
) -> SampledStep:
    """One virtual step from the members' ``prediction``: each row from one uniformly drawn member
    (Table I line 11), sampled around its mean with the fixed std of eqs. (2-3). A learned termination
    is sampled too, with the chosen member's probability: a cut at 0.5 never ended a virtual crash
    while the head was unsure (Urban-v0 after 1-2 refits: 0 of 18 real crashes have p > 0.5, so
    rollouts drove through obstacles; ``benchmarks/uncertainty_calibration.py``).

    :param frames: decoded next states -> the stored ones, applied before ``termination_fn`` reads them
    :return: next observations, the chosen member's continuing and terminal rewards, terminal flags
        (``termination_fn``, else the chosen member's learned head, else none) and which rows are finite
    """
    n_rows = len(actions)
    batch = th.arange(n_rows, device=actions.device)
    member = th.randint(model.ensemble_size, (n_rows,), device=actions.device)  # Table I line 11
    chosen = prediction.normalized[member, batch]
    chosen = chosen + noise_std * th.randn_like(chosen)  # eqs. (2-3): fixed-variance sample
    next_observations, rewards = model.decode(observations, chosen)
    next_observations = clip_observations(next_observations, observation_bounds)
    if frames is not None:
        next_observations = frames(next_observations)
    finite = finite_rows(next_observations, rewards, actions)
    if termination_fn is not None:
        dones = th.as_tensor(termination_fn(observations, actions, next_observations), device=actions.device).bool()
    elif prediction.terminal_logits is not None:  # "next state is terminal" ~ Bernoulli(sigmoid(logit))
        dones = th.rand(n_rows, device=actions.device) < th.sigmoid(prediction.terminal_logits[member, batch])
    else:
        dones = th.zeros(n_rows, dtype=th.bool, device=actions.device)
    terminal_rewards = None if prediction.terminal_rewards is None else prediction.terminal_rewards[member, batch]
    return SampledStep(next_observations, rewards, terminal_rewards, dones, finite)


@th.no_grad()
def sample_transition(
    model,
    prediction,
    observations: Observation,
    actions: th.Tensor,
    noise_std: float,
    observation_bounds: tuple[Observation, Observation] | None = None,
    termination_fn: TerminationFn | None = None,
    reward_term: RewardTermFn | None = None,
    frames: FrameRule | None = None,
    start: Observation | None = None,
    steps: int = 1,
) -> tuple[Observation, th.Tensor, th.Tensor, th.Tensor]:
    """One virtual transition (:func:`sample_step`), its reward the chosen member's terminal reward where
    the step ends (if the model predicts one) plus ``reward_term``.

    :param reward_term: ``next_observations -> (B,)`` reward added to the model's (e.g. the current NGU
        novelty of eq. (26), which the model does not predict)
    :param frames: the virtual frame rule (:data:`FrameRule`, ``virtual_image``); default the decoder's frames
    :param start: the rollout's real start states, ``steps`` steps before the next ones (default ``observations``)
    :return: next observations (clipped to the bounds), rewards, terminal flags and which rows are finite
    """
    start = observations if start is None else start
    if getattr(termination_fn, "reads_rollout_start", False):
        assert termination_fn is not None  # getattr(None, ...) gave False
        termination_fn = partial(termination_fn, start=start, steps=steps)
    rule = None if frames is None else (lambda decoded: frames(model, start, observations, decoded, steps))
    rule_first = rule is not None and cast(Any, frames).termination_reads_them  # else the termination reads the decoder's frame
    step = sample_step(
        model, prediction, observations, actions, noise_std, observation_bounds, termination_fn, rule if rule_first else None
    )
    rewards, finite = step.rewards, step.finite
    next_observations = rule(step.next_observations) if rule is not None and not rule_first else step.next_observations
    if step.terminal_rewards is not None:  # a virtual crash costs what the model learned crashes cost
        rewards = th.where(step.dones, step.terminal_rewards, rewards)
        finite = finite & th.isfinite(rewards)
    if reward_term is not None:  # eq. (27): the novelty of the virtual next state, as the real env would add it
        rewards = rewards + reward_term(next_observations).to(rewards)
    return next_observations, rewards, step.dones, finite


@th.no_grad()
def generate_rollouts(
    model,
    start_observations: Observation,
    act: Callable[[Observation], th.Tensor],
    truncation: Truncation,
    noise_std: float,
    observation_bounds: tuple[Observation, Observation] | None = None,
    termination_fn: TerminationFn | None = None,
    reward_term: RewardTermFn | None = None,
    frames: FrameRule | None = None,
) -> Rollouts:
    """Roll the policy ``act`` out in the ensemble ``model`` from ``start_observations``.

    :param model: an ensemble model (see :mod:`sb3_uambrl.models`)
    :param start_observations: ``(B, *obs_shape)`` real states sampled from D_E (Table I line 8),
        or a dict of such tensors for Dict observations
    :param act: policy mapping raw observations to [-1, 1] actions (Table I line 11)
    :param truncation: horizon rule and per-step threshold
    :param noise_std: the fixed std of eqs. (2-3), in standardised target units
    :param observation_bounds: ``(low, high)``: predicted states are clipped to the observation space
    :param termination_fn: ``(obs, action, next_obs) -> bool (B,)``; overrides the learned head
    :param reward_term: ``next_obs -> (B,)`` added to the model's reward (:func:`sample_transition`); the stored
        rows' terms are returned too (``Rollouts.reward_terms``)
    :param frames: the virtual frame rule (:func:`sample_transition`); default the decoder's frames
    """
    first = next(iter(start_observations.values())) if isinstance(start_observations, dict) else start_observations
    n_rollouts, device = len(first), first.device
    observations = start_observations
    rows = th.arange(n_rollouts, device=device)
    lengths = np.zeros(n_rollouts, dtype=np.int64)
    stored: list[tuple] = []
    n_uncertain = n_nonfinite = n_terminal = 0
    start_horizons = np.zeros(n_rollouts, dtype=np.int64)
    start_sigma2 = np.zeros(n_rollouts)
    horizons = th.zeros(n_rollouts, dtype=th.long, device=device)
    stored_terms: list[th.Tensor] = []
    reads_start = getattr(termination_fn, "reads_rollout_start", False)

    for step in range(truncation.max_steps):
        n_active = len(rows)
        if n_active == 0:
            break
        actions = act(observations)
        prediction = model(observations, actions)
        if step == 0:  # eq. (16) or the error model, calibrated; k* by eq. (18)
            sigma2, start_horizons = truncation.at_start(model, prediction, noise_std, observations, actions)
            start_sigma2 = sigma2.cpu().numpy()
            horizons = th.as_tensor(start_horizons, device=device)
        else:
            sigma2 = truncation.sigma2(model, prediction, noise_std, observations, actions)
        # a non-finite sigma^2 (eq. 18 then gives k* = 0) is dropped below and counted as non-finite
        alive = (step < horizons) | ~th.isfinite(sigma2)
        certain = sigma2 <= truncation.threshold  # per-step cut (conclusion)

        next_observations, rewards, dones, finite = sample_transition(
            model,
            prediction,
            observations,
            actions,
            noise_std,
            observation_bounds,
            termination_fn,
            None,
            frames,
            select_rows(start_observations, rows) if frames is not None or reads_start else None,
            step + 1,
        )
        if reward_term is not None:  # added here, as sample_transition adds it, to keep the stored rows' terms
            terms = reward_term(next_observations).to(rewards)
            rewards = rewards + terms
        finite &= th.isfinite(sigma2)
        n_nonfinite += int((alive & ~finite).sum())
        n_uncertain += int((alive & finite & ~certain).sum())
        keep = alive & certain & finite
        n_terminal += int((keep & dones).sum())
        if reward_term is not None:
            stored_terms.append(terms[keep])

        stored.append(
            (
                select_rows(observations, keep),
                actions[keep],
                select_rows(next_observations, keep),
                rewards[keep],
                dones[keep].float(),
            )
        )
        lengths[rows[keep].cpu().numpy()] += 1
        carry_on = keep & ~dones & (step + 1 < horizons)  # a rollout at its k* needs no further prediction
        observations, rows, horizons = select_rows(next_observations, carry_on), rows[carry_on], horizons[carry_on]

    if not stored:  # no step at all (a fixed horizon of 0)
        raise ValueError("rollouts need at least one step (max_steps >= 1)")
    columns = cast(
        "tuple[Observation, th.Tensor, Observation, th.Tensor, th.Tensor]",  # the five fields of each stored step
        tuple(_concatenate(list(column)) for column in zip(*stored)),
    )
    reward_terms = th.cat(stored_terms) if stored_terms else None
    return Rollouts(*columns, start_horizons, start_sigma2, lengths, n_uncertain, n_nonfinite, n_terminal, reward_terms)
