"""Injecting model rollouts into D_M (Table I lines 7-12): where rollouts start, the policy that acts in them,
the virtual frames, what an injection stores and logs, and the warning when injections keep storing nothing.

:class:`RolloutInjection` is mixed into :class:`~sb3_uambrl.UAMBRLSAC` (and so into MAB-SAC and MVE-SAC): it
reads the agent's D_E, ensemble, horizon rule (:mod:`sb3_uambrl.uambrl.horizon`) and D_M, and the rollouts
themselves are :func:`~sb3_uambrl.uambrl.rollouts.generate_rollouts`.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import obs_as_tensor

from sb3_uambrl.uambrl.arguments import require
from sb3_uambrl.uambrl.model_buffer import to_numpy
from sb3_uambrl.uambrl.rollouts import FrameRule, HeldFrames, generate_rollouts

if TYPE_CHECKING:
    from stable_baselines3 import SAC
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_uambrl.uambrl.horizon import Truncation
    from sb3_uambrl.uambrl.model_buffer import DictModelReplayBuffer, ModelReplayBuffer
    from sb3_uambrl.uambrl.rollouts import TerminationFn
    from sb3_uambrl.uambrl.virtual_novelty import VirtualNovelty

    _Base = SAC  # for mypy: the agent the mixin is part of
else:
    _Base = object  # at runtime a plain mixin

#: consecutive injections without a virtual transition before UAMBRLSAC warns (once)
EMPTY_INJECTIONS_WARNING = 10


class RolloutInjection(_Base):
    """The injections of a UAMBRLSAC agent (a mixin: the attributes it reads are UAMBRLSAC's)."""

    if TYPE_CHECKING:  # UAMBRLSAC's attributes and methods that the injections read
        replay_buffer: ReplayBuffer  # D_E, set up in _setup_model
        model_buffer: ModelReplayBuffer | DictModelReplayBuffer
        ensemble: Any
        termination_fn: TerminationFn | None
        uncertainty: str
        virtual_image: str
        ego_motion_frames: Any  # the env's rule (an EgoMotionFrames), or None
        rollout_start_window: int | None
        n_rollouts: int
        rollout_freq: int
        model_noise_std: float
        counts: dict[str, int]
        time_spent: dict[str, float]
        last_rollouts: dict[str, Any]
        _truncation: Truncation
        _observation_bounds: tuple[Any, Any] | None
        _steps_since_rollouts: int
        _empty_injections: int
        _warned_no_virtual_data: bool

        def virtual_novelty(self) -> VirtualNovelty | None: ...

    def _read_ego_motion_frames(self) -> None:
        """The env's ego-motion frame rule (a loaded agent without an env keeps its saved one)."""
        if self.env is not None:
            try:
                self.ego_motion_frames = self.env.env_method("ego_motion_frames", indices=0)[0]
            except AttributeError as error:
                raise ValueError(
                    "virtual_image='ego_motion' needs an env with an ego_motion_frames() method "
                    f"(the driving envs' UrbanDrivingEnv): {error}"
                ) from error
        require(
            self.ego_motion_frames is not None, "virtual_image='ego_motion' needs an env to read the ego-motion frame rule from"
        )
        self.ego_motion_frames.check_space(self.observation_space)

    @property
    def virtual_frames(self) -> FrameRule | None:
        """The virtual frame rule of rollouts and k-step measurements (``virtual_image``); None: the decoder's."""
        if self.virtual_image == "held":
            return HeldFrames()
        return self.ego_motion_frames if self.virtual_image == "ego_motion" else None

    def policy_observation(self, raw: Any) -> Any:
        """A raw observation (D_E's and the model's units) as the actor and critic see it: VecNormalize
        applied, if the env has one."""
        if self._vec_normalize_env is None:
            return raw
        return obs_as_tensor(self._vec_normalize_env.normalize_obs(to_numpy(raw)), self.device)

    def _rollout_action(self, observations: Any) -> th.Tensor:
        """pi_phi(s_t) for virtual states (Table I line 11): the stochastic actor, [-1, 1] actions."""
        return self.actor(self.policy_observation(observations), deterministic=False)

    def raw_last_observation(self) -> Any:
        """The observation the policy acts on next, in D_E's (unnormalised) units, batched over envs."""
        return self._last_original_obs if self._vec_normalize_env is not None else self._last_obs

    def rollout_start_states(self) -> Any:
        """Table I line 8: ``n_rollouts`` raw (unnormalised) states sampled from D_E, uniformly, or from
        its last ``rollout_start_window`` transitions."""
        if self.rollout_start_window is None:
            return self.replay_buffer.sample(self.n_rollouts).observations
        buffer = self.replay_buffer
        window = min(self.rollout_start_window, buffer.size())
        rows = (buffer.pos - np.random.randint(1, window + 1, size=self.n_rollouts)) % buffer.buffer_size
        return buffer._get_samples(rows).observations  # SB3's row lookup, as sample() does it

    def inject_rollouts(self) -> None:
        """Table I lines 7-12: M rollouts from real states into D_M, truncated by uncertainty."""
        started = time.perf_counter()
        self._steps_since_rollouts = 0
        self.policy.set_training_mode(False)
        novelty = self.virtual_novelty()
        rollouts = generate_rollouts(
            self.ensemble,
            self.rollout_start_states(),
            self._rollout_action,
            self._truncation,
            self.model_noise_std,
            self._observation_bounds,
            self.termination_fn,
            reward_term=novelty,
            frames=self.virtual_frames,
        )
        self.model_buffer.extend(
            rollouts.observations, rollouts.next_observations, rollouts.actions, rollouts.rewards, rollouts.dones
        )
        self.counts["virtual_transitions"] += len(rollouts.rewards)
        self.counts["rollouts"] += self.n_rollouts
        # eq. (18) gave no step at all, apart from rollouts cut mid-way by the per-step threshold
        self.counts["zero_horizon"] = self.counts.get("zero_horizon", 0) + int((rollouts.start_horizons == 0).sum())
        self.counts["truncated_uncertainty"] += rollouts.n_uncertain
        self.counts["nonfinite_dropped"] += rollouts.n_nonfinite
        self.counts["terminal"] += rollouts.n_terminal
        self.time_spent["rollouts"] += time.perf_counter() - started
        self._warn_if_no_virtual_data(len(rollouts.rewards), rollouts.start_sigma2)
        self.last_rollouts = {
            "k_star": rollouts.start_horizons,
            "start_sigma2": rollouts.start_sigma2,
            "lengths": rollouts.lengths,
            "cut_by_uncertainty": rollouts.n_uncertain,
            "terminal": rollouts.n_terminal,
        }
        record = self.logger.record
        record("uambrl/k_star_mean", float(rollouts.start_horizons.mean()))
        record("uambrl/k_star_min", int(rollouts.start_horizons.min()))
        record("uambrl/k_star_max", int(rollouts.start_horizons.max()))
        finite_sigma2 = rollouts.start_sigma2[np.isfinite(rollouts.start_sigma2)]
        record("uambrl/sigma2_start_mean", float(finite_sigma2.mean()) if len(finite_sigma2) else math.nan)
        record("uambrl/rollout_length_mean", float(rollouts.lengths.mean()))
        if novelty is not None:  # eq. (26) of the stored virtual next states next to the real ones' recent terms
            stored = rollouts.reward_terms if rollouts.reward_terms is not None else th.zeros(0)
            self.last_rollouts["novelty_term_mean"] = float(stored.mean()) if len(stored) else math.nan
            self.last_rollouts["real_novelty_term_mean"] = self._recent_real_novelty()
            record("uambrl/virtual_novelty_mean", self.last_rollouts["novelty_term_mean"])
            record("uambrl/real_novelty_mean", self.last_rollouts["real_novelty_term_mean"])
        for name, value in self.counts.items():
            record(f"uambrl/{name}", value)
        record("uambrl/model_buffer_size", self.model_buffer.size())
        record("time/rollouts_s", self.time_spent["rollouts"])

    def _recent_real_novelty(self) -> float:
        """Mean NGU term of the real transitions since the last injection (NaN without a record)."""
        buffer = self.replay_buffer
        terms = getattr(buffer, "novelty_rewards", None)
        n_rows = min(max(1, self.rollout_freq // self.n_envs), buffer.size())
        if terms is None or n_rows == 0:
            return math.nan
        rows = (buffer.pos - 1 - np.arange(n_rows)) % buffer.buffer_size  # wraps with the ring
        return float(terms[rows].mean())

    def _warn_if_no_virtual_data(self, n_stored: int, start_sigma2: np.ndarray) -> None:
        """Warn once when injections keep storing nothing: SAC then trains on real data alone."""
        self._empty_injections = 0 if n_stored else self._empty_injections + 1
        if self._empty_injections < EMPTY_INJECTIONS_WARNING or self._warned_no_virtual_data:
            return
        self._warned_no_virtual_data = True
        finite = start_sigma2[np.isfinite(start_sigma2)]
        message = (
            f"UAMBRLSAC: the last {EMPTY_INJECTIONS_WARNING} injections stored no virtual transition, so SAC trains on "
            f"real data alone. sigma^2 at the start states is {float(finite.mean()) if len(finite) else math.nan:.3g} "
            f"(uncertainty={self.uncertainty!r}); rollouts stop (eq. 18: k* = 0) above {self._truncation.threshold:.3g}. "
            "With 'calibrated' sigma^2 follows the model's holdout error (model/holdout_error): train the model more "
            "(model_max_gradient_steps, model_train_freq) or use uncertainty='disagreement' for the paper's raw eq. (16)."
        )
        warnings.warn(message, stacklevel=2)
        self.logger.log(message)
