"""Fitting the environment model (Sec. III, eq. 4; Table I line 3): the refit, the error model, the
calibration of σ² and the diagnostics measured at a refit, apart from the Dyna loop that calls them.

:class:`EnsembleFitting` is mixed into :class:`~sb3_uambrl.UAMBRLSAC` (and so into MAB-SAC and MVE-SAC): it
reads the agent's D_E (``replay_buffer``), its ensemble, optimiser, persistent bootstraps and holdout slots
(set up in ``_setup_model``) and the fitting settings of ``model_fit_kwargs``, and writes the calibration
factor into the horizon rule (:mod:`sb3_uambrl.uambrl.horizon`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.vec_env import VecFrameStack, unwrap_vec_wrapper

from sb3_uambrl.models.ensemble_training import TransitionData, draw_bootstrap_counts, fit_ensemble, select_rows
from sb3_uambrl.models.error_model import ErrorModel, error_model_settings, out_of_bag_targets
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel
from sb3_uambrl.models.vector_ensemble import VectorEnsembleModel
from sb3_uambrl.uambrl import real_rows
from sb3_uambrl.uambrl.arguments import has_image, require
from sb3_uambrl.uambrl.calibration import Calibration, calibrate
from sb3_uambrl.uambrl.multistep_error import multistep_error, out_of_bag_run_targets, real_runs, step_calibration
from sb3_uambrl.uambrl.rollouts import finite_rows
from sb3_uambrl.uambrl.virtual_novelty import rewards_without_novelty

if TYPE_CHECKING:
    from stable_baselines3 import SAC
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_uambrl.uambrl.horizon import Truncation
    from sb3_uambrl.uambrl.multistep_error import MultistepError
    from sb3_uambrl.uambrl.rollouts import FrameRule, TerminationFn
    from sb3_uambrl.uambrl.virtual_novelty import VirtualNovelty

    _Base = SAC  # for mypy: the agent the mixin is part of
else:
    _Base = object  # at runtime a plain mixin


class EnsembleFitting(_Base):
    """The refits of a UAMBRLSAC agent (a mixin: the attributes it reads are UAMBRLSAC's)."""

    if TYPE_CHECKING:  # UAMBRLSAC's attributes and methods that the refits read
        replay_buffer: ReplayBuffer  # D_E, set up in _setup_model
        ensemble: Any
        model_optimizer: th.optim.Optimizer
        error_model: ErrorModel | None
        error_model_optimizer: th.optim.Optimizer | None
        error_model_kwargs: dict[str, Any]
        model_class: type[th.nn.Module] | None
        model_kwargs: dict[str, Any]
        ensemble_size: int
        termination_fn: TerminationFn | None
        uncertainty: str
        virtual_image: str
        frame_stack: int | None
        model_train_freq: int
        model_learning_rate: float
        model_batch_size: int
        model_epochs: int
        model_patience: int
        model_holdout_ratio: float
        model_max_gradient_steps: int | Literal["auto"] | None
        model_warmup_gradient_steps: int | None
        model_diagnostics_freq: int
        model_noise_std: float
        uncertainty_calibration: float
        step_uncertainty_calibration: list[float] | None
        last_multistep: MultistepError | None
        last_refit_diagnosed: bool
        nonfinite_rows: int
        model_fits: int
        time_spent: dict[str, float]
        _model_seed: int
        _model_fitted: bool
        _steps_since_model_fit: int
        _truncation: Truncation
        _observation_bounds: tuple[Any, Any] | None

        def virtual_novelty(self) -> VirtualNovelty | None: ...

        def _generator_devices(self) -> list[th.device]: ...

        @property
        def virtual_frames(self) -> FrameRule | None: ...

        def _read_ego_motion_frames(self) -> None: ...

    #: log the k-step error of the rollouts truncation keeps at each refit (agents without rollouts: False)
    measures_rollout_error = True

    def model_rewards(self) -> np.ndarray:
        """The reward targets of the model, shaped like D_E's ``rewards``: the stored rewards, minus the
        recorded NGU term when virtual states get it from the live wrapper (``novelty_reward``)."""
        if self.virtual_novelty() is None:
            return self.replay_buffer.rewards
        return rewards_without_novelty(self.replay_buffer)

    def real_transitions(self) -> tuple[TransitionData, np.ndarray]:
        """All valid transitions of D_E as flat tensors (views of the buffer on CPU), and their slots.

        Rows holding a NaN or infinite value are left out and counted in ``nonfinite_rows``."""
        buffer = self.replay_buffer
        assert buffer is not None
        n_rows = buffer.buffer_size if buffer.full else buffer.pos
        row_index = np.arange(n_rows)
        rows = slice(0, n_rows)  # a slice keeps the arrays as views
        next_obs = select_rows(real_rows.next_observations(buffer), rows)
        n_transitions = len(row_index) * self.n_envs

        def flat(array: Any) -> Any:
            if isinstance(array, dict):
                return {key: flat(value) for key, value in array.items()}
            return th.as_tensor(array.reshape(n_transitions, *array.shape[2:]), device=self.device)

        terminals = buffer.dones[rows] * (1.0 - buffer.timeouts[rows])
        data = TransitionData(
            flat(select_rows(buffer.observations, rows)),
            flat(buffer.actions[rows]),
            flat(next_obs),
            flat(self.model_rewards()[rows]),
            flat(terminals),
        )
        slots = (row_index[:, None] * self.n_envs + np.arange(self.n_envs)).reshape(-1)
        finite = finite_rows(*data).cpu().numpy()
        self.nonfinite_rows = len(slots) - int(finite.sum())
        kept = real_rows.rows_with_next_observation(buffer)  # optimize_memory_usage: rows that lost theirs are left out
        if self.nonfinite_rows or kept is not None:  # kept out of fits, normalisers and calibration (a copy only then)
            index = np.flatnonzero(finite & (True if kept is None else kept[rows].reshape(-1)))
            return data.select(th.as_tensor(index, device=self.device)), slots[index]
        return data, slots

    def fit_model(self) -> None:
        """Table I line 3: train the ensemble on D_E (eq. 4), each member on its own bootstrap."""
        started = time.perf_counter()
        data, slots = self.real_transitions()
        self.ensemble.train()
        self.ensemble.fit_normalizers(data.observations, data.actions, data.next_observations, data.rewards, data.terminals)
        report = fit_ensemble(
            self.ensemble,
            self.model_optimizer,
            data,
            self._bootstrap_counts[slots],
            self._holdout_slots[slots],
            batch_size=self.model_batch_size,
            epochs=self.model_epochs,
            patience=self.model_patience,
            max_gradient_steps=self.model_gradient_step_cap(first_refit=self.model_fits == 0),
            out_of_bag_rng=np.random.default_rng([self._model_seed, self.model_fits]),
        )
        self.ensemble.eval()
        if self.error_model is not None:
            self.fit_error_model(data, slots)
        # diagnostics every diagnostics_freq-th refit; the calibration at every one where the horizon rule reads sigma^2
        self.last_refit_diagnosed = self.model_fits % self.model_diagnostics_freq == 0
        reads_sigma2 = self._truncation.reads_sigma2 or self.error_model is not None
        calibration = self.calibrate_uncertainty(data, slots) if self.last_refit_diagnosed or reads_sigma2 else None
        if self.measures_rollout_error and self.last_refit_diagnosed:
            holdout = np.flatnonzero(self._holdout_slots)
            self.last_multistep = multistep_error(
                self.ensemble,
                self.replay_buffer,
                self._truncation,
                self.model_noise_std,
                max_steps=self._truncation.max_steps,
                rng=np.random.default_rng(self._model_seed + self.model_fits),
                start_slots=holdout if len(holdout) else None,
                device=self.device,
                observation_bounds=self._observation_bounds,
                rewards=self.model_rewards(),
                frames=self.virtual_frames,
            )
        self._model_fitted = True
        self._steps_since_model_fit = 0
        self.model_fits += 1
        self.time_spent["model_fit"] += time.perf_counter() - started
        for name, value in report.train_parts.items():
            self.logger.record(f"model/{name}", value)
        self.logger.record("model/holdout_loss", report.holdout_loss)
        self.logger.record("model/nonfinite_rows", self.nonfinite_rows)
        self.logger.record("model/epochs", report.epochs)
        self.logger.record("model/gradient_steps", report.gradient_steps)
        self.logger.record("model/fits", self.model_fits)
        if calibration is not None:  # uncalibrated sigma^2 (eq. 16's, or the error model's) and the squared error, on holdout
            self.logger.record(
                "model/predicted_error" if self.error_model is not None else "model/disagreement", calibration.disagreement
            )
            self.logger.record("model/holdout_error", calibration.error)
            self.logger.record("model/calibration_factor", self.uncertainty_calibration)
        if self.last_multistep is not None:  # k-step error of the rollouts truncation would keep (real sub-trajectories)
            for k, (error, kept) in enumerate(zip(self.last_multistep.error, self.last_multistep.kept), start=1):
                self.logger.record(f"model/k_step_error_{k}", error)
                self.logger.record(f"model/k_step_kept_{k}", kept)
        self.logger.record("time/model_fit_s", self.time_spent["model_fit"])

    def fit_error_model(self, data: TransitionData, slots: np.ndarray) -> None:
        """Train the error model on the out-of-bag errors of D_E's continuing training rows (the holdout
        rows calibrate it; :mod:`sb3_uambrl.models.error_model`)."""
        settings = error_model_settings(self.error_model_kwargs)
        rng = np.random.default_rng([self._model_seed, self.model_fits, 2])
        training = ~self._holdout_slots[slots]
        continuing = data.terminals.cpu().numpy().reshape(-1) < 0.5
        rows = np.flatnonzero(training & continuing)
        if len(rows) == 0:  # no continuing training row yet: every training row (or every row, as the fit does)
            rows = np.flatnonzero(training) if training.any() else np.arange(len(slots))
        rows = rng.permutation(rows)[: settings["max_rows"]]
        assert self.error_model is not None and self.error_model_optimizer is not None  # fit_model calls it with one
        if self.error_model.horizon > 1:  # k-step targets along the runs of D_E that start at these rows
            features, log_errors = out_of_bag_run_targets(
                self.ensemble,
                self.error_model,
                self.replay_buffer,
                slots[rows],
                self._bootstrap_counts[slots][rows],
                self.model_noise_std**2,
                self.model_rewards(),
                self._observation_bounds,
                frames=self.virtual_frames,
            )
        else:
            features, log_errors = out_of_bag_targets(
                self.ensemble,
                self.error_model,
                data.select(th.as_tensor(rows, device=self.device)),
                self._bootstrap_counts[slots][rows],
                self.model_noise_std**2,
            )
        self.logger.record("model/error_model_rows", len(log_errors))
        if len(log_errors) == 0:  # no member left any of these rows out (tiny D_E): the model stays as it is
            return
        self.error_model.train()
        loss = self.error_model.fit(
            self.error_model_optimizer, features, log_errors, settings["gradient_steps"], settings["batch_size"], rng
        )
        self.error_model.eval()
        self.logger.record("model/error_model_loss", loss)

    def calibrate_uncertainty(self, data: TransitionData, slots: np.ndarray, max_rows: int = 1024) -> Calibration:
        """Holdout error and uncalibrated sigma^2 (eq. 16's disagreement, or the error model's prediction);
        except with ``uncertainty="disagreement"`` their ratio becomes the factor on sigma^2
        (:mod:`sb3_uambrl.uambrl.calibration`)."""
        rows = np.flatnonzero(self._holdout_slots[slots])
        if len(rows) == 0:  # no holdout (ratio 0 or a tiny D_E): the training rows, an optimistic error
            rows = np.arange(len(slots))
        rows = np.random.permutation(rows)[:max_rows]
        calibration = calibrate(
            self.ensemble,
            data.select(th.as_tensor(rows, device=self.device)),
            self.model_noise_std**2,
            error_model=self.error_model,
        )
        if self.uncertainty != "disagreement":
            self.uncertainty_calibration = calibration.factor
            self._truncation = dataclasses.replace(self._truncation, scale=calibration.factor)
        if self.error_model is not None and self.error_model.horizon > 1:  # a factor per open-loop step
            continuing = rows[data.terminals.cpu().numpy().reshape(-1)[rows] < 0.5]
            runs = real_runs(
                self.replay_buffer,
                slots[continuing if len(continuing) else rows],
                self.error_model.horizon,
                self.device,
                self.model_rewards(),
            )
            self.step_uncertainty_calibration = step_calibration(
                self.ensemble, self.error_model, runs, self.model_noise_std**2, self._observation_bounds, self.virtual_frames
            )
            self._truncation = dataclasses.replace(self._truncation, step_scales=tuple(self.step_uncertainty_calibration))
            for k, factor in enumerate(self.step_uncertainty_calibration, start=1):
                self.logger.record(f"model/step_calibration_factor_{k}", factor)
        return calibration

    def model_gradient_step_cap(self, first_refit: bool = False) -> int | None:
        """The gradient-step cap of one refit (``model_max_gradient_steps``, with "auto" resolved;
        ``model_warmup_gradient_steps`` for the ``first_refit`` where it is set)."""
        if first_refit and self.model_warmup_gradient_steps is not None:
            return self.model_warmup_gradient_steps
        if self.model_max_gradient_steps != "auto":
            return self.model_max_gradient_steps
        train_freq = cast(TrainFreq, self.train_freq)  # converted by SB3's _setup_model
        if self.gradient_steps < 0 or train_freq.unit != TrainFrequencyUnit.STEP:
            updates_per_transition = 1.0  # SB3's gradient_steps=-1, or per-episode training: about one per step
        else:
            updates_per_transition = self.gradient_steps / (train_freq.frequency * self.n_envs)
        return max(1, math.ceil(self.model_train_freq * updates_per_transition))

    # ------------------------------------------------------------------ construction (in _setup_model)
    def _setup_ensemble(self) -> None:
        """In ``_setup_model``: the ensemble (its members seeded from the model seed, SAC's stream untouched), its
        optimiser, the error model, and the persistent bootstraps and holdout slots of D_E."""
        with th.random.fork_rng(devices=self._generator_devices()):  # members seed themselves; SAC's stream stays
            self.ensemble = self._make_ensemble()
        require(
            self.virtual_image != "held" or getattr(self.ensemble, "can_hold_frames", False),
            "virtual_image='held' needs a Dict observation with image and vector keys (the driving envs'): the "
            f"held frames stay fixed, so only the vector keys can change; got {self.observation_space}",
        )
        require(
            getattr(self.ensemble, "image_head", True) or self.virtual_image == "ego_motion",
            f"an image model without a decoder (image_head=False) needs virtual_image='ego_motion', which draws the "
            f"virtual frames itself; virtual_image={self.virtual_image!r} stores or reads the decoder's frame",
        )
        if self.virtual_image == "ego_motion":
            self._read_ego_motion_frames()
        self.model_optimizer = th.optim.Adam(self.ensemble.parameters(), lr=self.model_learning_rate)
        self._make_error_model()
        # persistent bootstraps and holdout, one entry per slot of D_E (see models/ensemble_training.py)
        rng = np.random.default_rng(self._model_seed)
        n_slots = self.replay_buffer.buffer_size * self.n_envs
        self._bootstrap_counts = draw_bootstrap_counts(rng, n_slots, self.ensemble_size)
        self._holdout_slots = rng.random(n_slots) < self.model_holdout_ratio

    def _make_ensemble(self) -> th.nn.Module:
        model_class = self.model_class
        kwargs: dict[str, Any] = {"learn_termination": self.termination_fn is None}
        if model_class is None:  # images or Dicts holding one -> Fig. 2 members; vectors and discrete values -> MLP members
            model_class = ImageEnsembleModel if has_image(self.observation_space) else VectorEnsembleModel
        if isinstance(model_class, type) and issubclass(model_class, ImageEnsembleModel):
            kwargs["learn_termination"] = True  # its head also prices terminal steps, whoever decides them
            if "frame_stack" in self.model_kwargs:
                self.frame_stack = self.model_kwargs["frame_stack"]
            elif self.frame_stack is None:  # read once from the env, then saved with the model
                stack = unwrap_vec_wrapper(self.env, VecFrameStack) if self.env is not None else None
                self.frame_stack = stack.stacked_obs.n_stack if stack is not None else 1
            kwargs["frame_stack"] = self.frame_stack  # predict the newest frame only
            if self.virtual_image == "ego_motion":  # nothing reads the decoder's frame: sigma^2 leaves it out
                kwargs["uncertainty_groups"] = ("physical", "reward")
            carried = getattr(self.termination_fn, "carried_keys", ())
            if carried:  # what the crash rule reads at the start (the road users' boxes): carried, not predicted
                kwargs["carried_keys"] = tuple(carried)
        kwargs.update({key: value for key, value in self.model_kwargs.items() if key != "seed"})  # seed: _model_seed
        model = model_class(
            self.observation_space, self.action_space, ensemble_size=self.ensemble_size, seed=self._model_seed, **kwargs
        )
        return model.to(self.device)

    def _bounds(self, space: spaces.Space) -> tuple[Any, Any] | None:
        """(low, high) tensors that virtual states are clipped to, per Box key of a Dict; images are kept in range by
        the model, discrete values are categories of their space by decoding (:mod:`~sb3_uambrl.models.observation_codec`)."""
        if isinstance(space, spaces.Dict):
            bounds: dict[str, Any] = {key: self._bounds(subspace) for key, subspace in space.spaces.items()}  # None: no Box
            bounds = {key: bound for key, bound in bounds.items() if bound is not None}
            if not bounds:
                return None
            return {key: bound[0] for key, bound in bounds.items()}, {key: bound[1] for key, bound in bounds.items()}
        if not isinstance(space, spaces.Box):
            return None
        return cast(
            "tuple[Any, Any]",
            tuple(th.as_tensor(bound, dtype=th.float32, device=self.device) for bound in (space.low, space.high)),
        )

    def _make_error_model(self) -> None:
        """The error model and its optimiser with ``uncertainty="error_model"``, else ``None``; its weights
        drawn from a generator of their own, so the rest of the setup draws what it would without it."""
        self.error_model, self.error_model_optimizer = None, None
        if self.uncertainty != "error_model":
            return
        settings = error_model_settings(self.error_model_kwargs)
        with th.random.fork_rng(devices=[]):
            th.manual_seed(self._model_seed + 2)
            self.error_model = ErrorModel(
                self.observation_space,
                get_action_dim(self.action_space),
                settings["hidden_sizes"],
                settings["pooled_size"],
                settings["horizon"],
                tuple(getattr(self.ensemble, "carried_keys", ())),
            ).to(self.device)
        self.error_model.eval()
        self.error_model_optimizer = th.optim.Adam(self.error_model.parameters(), lr=settings["learning_rate"])
