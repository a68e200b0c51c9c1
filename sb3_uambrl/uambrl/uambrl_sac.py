"""UA-MBRL: uncertainty-aware model-based SAC (Wu, Huang, Lv; Sec. IV, Table I)."""

from __future__ import annotations

import contextlib
import io
import pathlib
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.sac.policies import SACPolicy

from sb3_uambrl.models.error_model import ErrorModel
from sb3_uambrl.uambrl.arguments import (
    RENAMED,
    check_model_fit,
    check_policy_fits_observations,
    check_top_level,
    check_uncertainty,
    check_virtual_data,
    group_settings,
    refuse_renamed,
    resolve_termination_fn,
)
from sb3_uambrl.uambrl.horizon import Truncation, default_threshold
from sb3_uambrl.uambrl.injection import RolloutInjection
from sb3_uambrl.uambrl.mixed_sampler import MixedSampler
from sb3_uambrl.uambrl.model_buffer import DictModelReplayBuffer, ModelReplayBuffer
from sb3_uambrl.uambrl.model_fitting import EnsembleFitting
from sb3_uambrl.uambrl.multistep_error import MultistepError
from sb3_uambrl.uambrl.policies import PaperCnnPolicy
from sb3_uambrl.uambrl.rollouts import TerminationFn
from sb3_uambrl.uambrl.saved_zip import legacy_grouped_arguments, networks_fit_the_saved_ones, require_ensemble_in_zip
from sb3_uambrl.uambrl.virtual_novelty import VirtualNovelty, record_novelty

SelfUAMBRLSAC = TypeVar("SelfUAMBRLSAC", bound="UAMBRLSAC")


class UAMBRLSAC(EnsembleFitting, RolloutInjection, SAC):
    """Uncertainty-aware model-based SAC (UA-MBRL).

    "Uncertainty-Aware Model-Based Reinforcement Learning with Application to Autonomous Driving",
    Wu, Huang, Lv (IEEE T-IV, 2022). SAC (Sec. IV-A) plus an ensemble of action-conditioned environment
    models (Sec. III) trained on the real buffer D_E, whose rollouts fill a second buffer D_M of virtual
    transitions; each rollout's length follows the ensemble's uncertainty at its start state (eq. 18),
    and a running rollout stops at the first step whose uncertainty passes a threshold (Table I).

    The loop's parts: refits (:mod:`~sb3_uambrl.uambrl.model_fitting`), the horizon rule of eqs. (16-18) and its
    calibration (:mod:`~sb3_uambrl.uambrl.horizon`), injections into D_M (:mod:`~sb3_uambrl.uambrl.injection`) and
    SAC's updates on batches of D_E and D_M (:meth:`train`).

    Arguments shared with :class:`~stable_baselines3.SAC` (``policy`` ... ``_init_setup_model``) mean the
    same there; the paper's Table III values for driving are in ``hyperparams/uambrl_sac.yml``.

    :param policy: The policy model to use: SAC's ``"MlpPolicy"`` and ``"MultiInputPolicy"`` (any Dict),
        or ``"CnnPolicy"``, the paper's actor and critic (Tables II-III) on an image or a Dict with an
        ``"image"`` key
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: learning rate of the SAC networks (Table III: 1e-4)
    :param buffer_size: capacity of the real buffer D_E (Table III's "2e15" is not a usable size)
    :param learning_starts: env steps collected before SAC updates and the first model fit
    :param batch_size: SAC mini-batch size, real and virtual rows together (Table III: 64)
    :param tau: soft update coefficient of the target critics (Table III: 0.005)
    :param gamma: discount factor (Table III: 0.97)
    :param train_freq: update the SAC networks every ``train_freq`` steps
    :param gradient_steps: SAC updates after each rollout (see ``train_freq``)
    :param action_noise: action noise type (None by default)
    :param replay_buffer_class: class of D_E
    :param replay_buffer_kwargs: keyword arguments of D_E
    :param optimize_memory_usage: SB3's memory-efficient D_E (``replay_buffer_kwargs=dict(handle_timeout_termination=False)``,
        as SB3 requires): rows whose next observation it overwrote (an episode's last, the oldest) are left out of
        the model's fits (:mod:`~sb3_uambrl.uambrl.real_rows`), so the learned termination head sees no terminal
        row: give a ``termination_fn`` where episodes end by termination
    :param n_steps: must be 1 (n-step returns are not defined for virtual transitions)
    :param ent_coef: entropy coefficient alpha (Table III fixes 0.005; "auto" learns it)
    :param target_update_interval: update the target network every ``target_update_interval`` steps
    :param target_entropy: target entropy when learning ``ent_coef``
    :param use_sde: use generalized State Dependent Exploration
    :param sde_sample_freq: sample a new gSDE noise matrix every n steps
    :param use_sde_at_warmup: use gSDE instead of uniform sampling during the warm-up
    :param stats_window_size: window size for the rollout logging
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation
    :param verbose: verbosity level: 0 none, 1 info, 2 debug
    :param seed: seed of the pseudo random generators (and, unless ``model_seed`` is set, of the ensemble members
        and bootstraps). Refits and rollouts draw from streams of their own derived from it, so SAC's draws
        (exploration noise, batches) are those of ``SAC`` with the same seed until virtual data enters a batch (ours)
    :param device: device (cpu, cuda, ...) for the SAC networks and the ensemble
    :param _init_setup_model: whether or not to build the networks at the creation of the instance
    :param ensemble_size: number N of ensemble members (eq. 5; the paper uses 5); at least 2
    :param model_class: ensemble model class (Sec. III); by default chosen from the observation space (vector
        observations: :class:`~sb3_uambrl.models.VectorEnsembleModel`; images and Dicts:
        :class:`~sb3_uambrl.models.image_ensemble.ImageEnsembleModel`, Fig. 2, which also gets
        ``frame_stack`` from a ``VecFrameStack`` around the env, kept in the attribute ``frame_stack``).
        Called as ``model_class(observation_space, action_space, ensemble_size=..., seed=..., **model_kwargs)``
    :param model_kwargs: keyword arguments of ``model_class`` (e.g. ``hidden_sizes``, ``image_head``; the
        advanced options page lists the research ones). ``"seed"`` seeds the model's own streams (members,
        bootstraps, refit batches, rollout draws, the mixing's splits; default ``seed``): with ``seed`` fixed,
        another model seed redraws only what the model adds (ours)
    :param model_train_freq: refit the ensemble on D_E every this many env steps (Table I line 3)
    :param model_fit_kwargs: how each refit trains the ensemble (eq. 4), defaults in
        :data:`~sb3_uambrl.uambrl.arguments.MODEL_FIT_DEFAULTS`: ``learning_rate`` (Adam; Table III: 5e-4),
        ``batch_size`` (per member; Table III: 128), at most ``epochs`` over D_E within ``max_gradient_steps``,
        ``holdout_ratio`` (fixed slots of D_E kept out to stop early; 0 disables it), ``patience`` (epochs
        without holdout improvement), ``max_gradient_steps`` (the cap of one refit: ``"auto"`` gives the
        ensemble as many steps as SAC makes updates between two refits, an int fixes it, None removes it),
        ``warmup_gradient_steps`` (the cap of the first refit only; None: the same)
    :param termination_fn: ``(obs, action, next_obs) -> bool tensor`` marking terminal virtual states; one whose
        ``reads_rollout_start`` is True also gets the rollout's real start states and the steps since them. Or a
        string: an import path (``"package.module.function"``), or the name of an env method that builds the
        env's rule (the driving YAMLs' ``"footprint_crash"``,
        :class:`~sb3_uambrl.envs.footprint_crash.FootprintCrash`). None learns a termination head on D_E's
        terminal flags (time-limit truncations excluded). The image model learns the head either way: its
        second output is the reward of a terminal step, used where ``termination_fn`` ends one
    :param uncertainty: sigma^2 of eqs. (16-18): ``"calibrated"`` (default) scales eq. (16)'s disagreement by
        holdout error / holdout disagreement at every refit (:mod:`sb3_uambrl.uambrl.calibration`);
        ``"disagreement"`` is the paper's raw eq. (16); ``"error_model"`` (ours) predicts the ensemble's error
        from the state, the action and eq. (16) with an MLP trained on out-of-bag errors at every refit,
        calibrated the same way (:mod:`sb3_uambrl.models.error_model`)
    :param uncertainty_kwargs: the rest of the horizon rule, defaults in
        :data:`~sb3_uambrl.uambrl.arguments.UNCERTAINTY_DEFAULTS`: ``noise_std``, the members' fixed output std
        (eqs. 2-3) in units of the data's std, with which virtual transitions are sampled and which is the
        aleatoric term of eq. (16); ``k_max``, the clip of eq. (18)'s k* to [0, k_max]; ``threshold``, a running
        rollout stops before the first step whose sigma^2 exceeds it (the conclusion; None: (k_base - 0.5) /
        omega, above which eq. (18) starts no rollout); ``error_model``, the error model's settings with
        ``uncertainty="error_model"`` (:data:`~sb3_uambrl.models.error_model.ERROR_MODEL_DEFAULTS`; its
        ``horizon`` K > 1 sets k* from K predicted open-loop step errors instead of eq. (18)'s line)
    :param k_base: eq. (18) baseline rollout length
    :param omega: eq. (18) slope: k* = round(-omega * sigma^2 + k_base)
    :param rollout_horizon: ``"adaptive"`` for eq. (18), or a fixed number of steps (Fig. 10's ablation, no
        uncertainty cut unless ``uncertainty_kwargs["threshold"]`` is given)
    :param n_rollouts: rollouts M started per injection, from states sampled from D_E (Table I line 7)
    :param rollout_freq: inject M rollouts every this many env steps (after the first model fit)
    :param real_ratio: fraction of each SAC mini-batch drawn from D_E, the rest from D_M (Table I line 13);
        with the default ``"proportional"`` mixing the minimum fraction (``virtual_data_kwargs``)
    :param model_buffer_size: capacity of D_M (virtual transitions; the oldest are overwritten), small, so it
        holds only recent rollouts of the current model and policy
    :param virtual_image: what the image keys of a virtual observation hold (Dict observations):
        ``"predicted"`` (default), the decoder's frame (Fig. 2, Table I line 11); ``"held"`` (ours), the
        rollout's start frame, the vector keys, reward and termination still predicted; ``"ego_motion"``
        (ours), the start frame seen from the predicted ego pose (the env's ``ego_motion_frames()`` rule,
        :mod:`sb3_uambrl.envs.ego_motion_frames`), the driving YAMLs' choice. With ``"ego_motion"`` sigma^2 of
        eqs. (16-18) covers the physical and reward outputs only (nothing reads the decoder's frame), and the
        image model may drop its decoder (``model_kwargs={"image_head": False}``)
    :param rollout_start_window: where rollouts start, which Table I line 8 says only "sampled from D_E":
        ``None`` (default) uniformly over D_E; an int N (ours) uniformly over its last N real transitions, so
        virtual data follows the states the current policy reaches
    :param virtual_data_kwargs: how virtual transitions enter SAC's batches and what reward they carry, which
        Table I leaves open; defaults in :data:`~sb3_uambrl.uambrl.arguments.VIRTUAL_DATA_DEFAULTS`:
        ``mixing``, ``"proportional"`` draws D_M's rows in proportion to its share of D_E and D_M, at most
        ``1 - real_ratio``, ``"fixed"`` always ``1 - real_ratio``
        (:class:`~sb3_uambrl.uambrl.mixed_sampler.MixedSampler`); ``novelty_reward``, where the NGU term of
        eq. (27) of a virtual step comes from: ``"recompute"``, the live wrapper's current novelty of the
        virtual next state (the model fits the reward without it), or ``"model"``, predicted with the reward
        (Table I as printed; :mod:`sb3_uambrl.uambrl.virtual_novelty`)
    :param renamed: 0.1's argument names raise a ``TypeError`` that names their new home
        (:data:`~sb3_uambrl.uambrl.arguments.RENAMED`)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        **SAC.policy_aliases,
        "CnnPolicy": PaperCnnPolicy,  # Tables II-III; takes an image Box or a Dict with an "image" key
    }  # "MlpPolicy" and "MultiInputPolicy" are SAC's (CombinedExtractor for any Dict)
    ensemble: Any  # a model_class instance: an nn.Module with the ensemble interface (sb3_uambrl.models)
    model_optimizer: th.optim.Optimizer
    error_model: ErrorModel | None  # uncertainty="error_model" only
    error_model_optimizer: th.optim.Optimizer | None
    model_buffer: ModelReplayBuffer | DictModelReplayBuffer
    if TYPE_CHECKING:  # set from the grouped dicts by _resolve_grouped_arguments (RENAMED)
        k_max: int
        uncertainty_threshold: float | None
        mixing: str
        novelty_reward: str

    def __init__(
        self,
        policy: str | type[SACPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        ensemble_size: int = 5,
        model_class: type[th.nn.Module] | None = None,
        model_kwargs: dict[str, Any] | None = None,
        model_train_freq: int = 50,
        model_fit_kwargs: dict[str, Any] | None = None,
        termination_fn: TerminationFn | str | None = None,
        uncertainty: str = "calibrated",
        uncertainty_kwargs: dict[str, Any] | None = None,
        k_base: float = 5.0,
        omega: float = 20.0,
        rollout_horizon: str | int = "adaptive",
        n_rollouts: int = 400,
        rollout_freq: int = 10,
        real_ratio: float = 0.5,
        model_buffer_size: int = 10_000,
        virtual_image: str = "predicted",
        rollout_start_window: int | None = None,
        virtual_data_kwargs: dict[str, Any] | None = None,
        **renamed: Any,
    ):
        refuse_renamed(renamed)  # a 0.1 name gets a TypeError naming its new home
        model_kwargs = dict(model_kwargs or {})
        check_top_level(ensemble_size, real_ratio, k_base, omega, rollout_horizon, model_train_freq, rollout_freq, n_rollouts,
                        model_buffer_size, virtual_image, rollout_start_window, model_kwargs.get("seed"))  # fmt: skip
        policy_name = policy  # SB3's Dict check reads the string, resolved here before SAC sees it
        if isinstance(policy, str):  # resolve here: SB3 refuses the string "CnnPolicy" for Dict observations
            policy = cast("type[SACPolicy]", self._get_policy_from_name(policy))  # SAC's aliases and PaperCnnPolicy
        if n_steps != 1:
            raise ValueError(f"UAMBRLSAC supports n_steps=1 only (virtual transitions are one-step), got {n_steps}")
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if self.env is not None:
            check_policy_fits_observations(policy_name, self.observation_space)
        self.ensemble_size = ensemble_size
        self.model_class = model_class
        self.model_kwargs = model_kwargs
        self.model_train_freq = model_train_freq
        self.model_fit_kwargs = dict(model_fit_kwargs or {})
        self.termination_fn = resolve_termination_fn(termination_fn, self.env)
        self.uncertainty = uncertainty
        self.uncertainty_kwargs = dict(uncertainty_kwargs or {})
        self.k_base = k_base
        self.omega = omega
        self.rollout_horizon = rollout_horizon
        self.n_rollouts = n_rollouts
        self.rollout_freq = rollout_freq
        self.real_ratio = real_ratio
        self.model_buffer_size = model_buffer_size
        self.virtual_image = virtual_image
        self.rollout_start_window = rollout_start_window
        self.virtual_data_kwargs = dict(virtual_data_kwargs or {})
        self._resolve_grouped_arguments()
        #: factor applied to sigma^2 (holdout error / holdout disagreement at the last refit; 1 for "disagreement")
        self.uncertainty_calibration = 1.0
        #: with a k-step error model (uncertainty_kwargs error_model horizon K > 1): the factor of each of its K steps
        self.step_uncertainty_calibration: list[float] | None = None
        self.ego_motion_frames = None  # the env's rule, read in _setup_model (virtual_image="ego_motion")
        self._novelty_source: tuple[Any, VirtualNovelty | None] | None = None  # (env, its novelty), see virtual_novelty()
        # the model's seed is drawn once and saved, so bootstraps and members are rebuilt identically on load
        model_seed = seed if model_kwargs.get("seed") is None else model_kwargs["seed"]
        self._model_seed = int(model_seed) if model_seed is not None else int(np.random.randint(0, 2**31 - 1))
        self._model_fitted = False
        self.last_refit_diagnosed = False  # whether the last refit ran the diagnostics (model_fit_kwargs diagnostics_freq)
        self._steps_since_model_fit = 0
        self._steps_since_rollouts = 0
        self.model_fits = 0
        self.counts = dict.fromkeys(
            ("virtual_transitions", "rollouts", "zero_horizon", "truncated_uncertainty", "nonfinite_dropped", "terminal"), 0
        )
        self.nonfinite_rows = 0  # rows of D_E left out of the last refit for a NaN/inf value
        self._empty_injections = 0  # injections in a row that stored nothing (a warning at EMPTY_INJECTIONS_WARNING)
        self._warned_no_virtual_data = False
        #: frames per image stack (ImageEnsembleModel); None: read from a VecFrameStack in _setup_model
        self.frame_stack: int | None = None
        self.time_spent = {"sac_updates": 0.0, "model_fit": 0.0, "rollouts": 0.0}
        #: k* (eq. 18), sigma^2 at the start states and lengths of the last injection (diagnostics, Fig. 9)
        self.last_rollouts: dict[str, Any] = {}
        #: k-step error and kept fraction of rollouts on real sub-trajectories at the last refit
        self.last_multistep: MultistepError | None = None
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup / save
    def _resolve_grouped_arguments(self) -> None:
        """The grouped dicts' entries, defaults filled in, as the attributes the loop reads (``model_epochs``,
        ``model_noise_std``, ``k_max``, ``mixing``, ...); again in ``_setup_model``, after ``load()`` may have
        replaced a dict."""
        fit = group_settings("model_fit_kwargs", self.model_fit_kwargs)
        check_model_fit(fit)
        horizon_rule = group_settings("uncertainty_kwargs", self.uncertainty_kwargs)
        check_uncertainty(self.uncertainty, horizon_rule, self.rollout_horizon)
        virtual = group_settings("virtual_data_kwargs", self.virtual_data_kwargs)
        check_virtual_data(virtual)
        for group, values in (("model_fit_kwargs", fit), ("uncertainty_kwargs", horizon_rule), ("virtual_data_kwargs", virtual)):
            for old, (home, key) in RENAMED.items():
                if home == group:
                    setattr(self, old, values[key])
        self.error_model_kwargs = dict(self.error_model_kwargs or {})
        self.model_seed = self.model_kwargs.get("seed")
        self.model_diagnostics_freq = fit["diagnostics_freq"]

    def _setup_model(self) -> None:
        # load() sets saved and keyword attributes after __init__: checked and resolved here too
        self.termination_fn = resolve_termination_fn(self.termination_fn, self.env)
        self._resolve_grouped_arguments()
        self._novelty_source = None
        self.virtual_novelty()  # a SubprocVecEnv with an NGU wrapper is refused here
        super()._setup_model()
        self._setup_ensemble()  # the ensemble, its optimiser, the error model, bootstraps and holdout
        buffer_class = cast(
            "Callable[..., ModelReplayBuffer | DictModelReplayBuffer]",  # each gets the space it suits
            DictModelReplayBuffer if isinstance(self.observation_space, spaces.Dict) else ModelReplayBuffer,
        )
        self.model_buffer = buffer_class(
            self.model_buffer_size,
            self.observation_space,
            self.action_space,
            device=self.device,
            handle_timeout_termination=False,
        )
        threshold = self.uncertainty_threshold
        if threshold is None:
            threshold = default_threshold(self.rollout_horizon, self.k_base, self.omega)
        step_calibration = None if self.step_uncertainty_calibration is None else tuple(self.step_uncertainty_calibration)
        self._truncation = Truncation(self.rollout_horizon, self.k_base, self.omega, self.k_max, threshold,
                                      self.uncertainty_calibration, self.error_model, step_calibration)  # fmt: skip
        self._observation_bounds = self._bounds(self.observation_space)
        self._mixing_rng = np.random.default_rng(self._model_seed + 1)  # binomial splits of "proportional" mixing
        self._model_draw_seeds = np.random.default_rng([self._model_seed, 3])  # see _model_draws

    def _generator_devices(self) -> list[th.device]:
        return [self.device] if self.device.type == "cuda" else []

    @contextlib.contextmanager
    def _model_draws(self) -> Iterator[None]:
        """Refits and rollouts draw from streams of their own (seeded from ``_model_seed``): SAC's global
        torch and NumPy generators are left as they were, so an agent whose virtual data never enters a
        batch draws SAC's exploration noise and batches, draw for draw, and a comparison with SAC on the
        same seed differs only in what the model adds (ours)."""
        numpy_state = np.random.get_state()
        with th.random.fork_rng(devices=self._generator_devices()):
            seed = int(self._model_draw_seeds.integers(2**31))
            th.manual_seed(seed)
            np.random.seed(seed)
            try:
                yield
            finally:
                np.random.set_state(numpy_state)

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "ensemble",
            "model_optimizer",
            "error_model",
            "error_model_optimizer",
            "model_buffer",
            "_bootstrap_counts",
            "_holdout_slots",
            "_truncation",
            "_observation_bounds",
            "last_rollouts",
            "last_multistep",
            "_mixing_rng",
            "_model_draw_seeds",
            "_novelty_source",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        extra = ["error_model", "error_model_optimizer"] if self.error_model is not None else []
        return [*state_dicts, "ensemble", "model_optimizer", *extra], variables

    @classmethod
    def load(cls, path: str | pathlib.Path | io.BufferedIOBase, env: GymEnv | None = None, device: th.device | str = "auto",
             custom_objects: dict[str, Any] | None = None, print_system_info: bool = False, force_reset: bool = True,
             **kwargs: Any) -> UAMBRLSAC:  # fmt: skip
        """SB3's ``load``, after checking that the zip was saved by UAMBRLSAC (it holds the ensemble); a zip saved by
        0.1 gets its flat model settings as 0.2's grouped dicts. A dict given here replaces the saved one whole.

        :raises ValueError: if a keyword argument builds networks of other shapes than the saved ones"""
        given = [*kwargs, *(custom_objects or {})]
        for group, values in legacy_grouped_arguments(require_ensemble_in_zip(path)).items():
            kwargs.setdefault(group, values)  # a 0.1 zip: its flat settings, as 0.2's dicts
        with networks_fit_the_saved_ones(path, given):
            model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        for param_group in model.model_optimizer.param_groups:  # the saved optimiser's state holds the saved rate
            param_group["lr"] = model.model_learning_rate
        return model

    def save_model_buffer(self, path: str) -> None:
        """Save D_M (left out of ``save()``'s zip) to a pickle file, like ``save_replay_buffer``."""
        save_to_pkl(path, self.model_buffer, self.verbose)

    def load_model_buffer(self, path: str) -> None:
        """Load D_M saved by :meth:`save_model_buffer`."""
        buffer = load_from_pkl(path, self.verbose)
        expected = DictModelReplayBuffer if isinstance(self.observation_space, spaces.Dict) else ModelReplayBuffer
        if not isinstance(buffer, expected):  # a Dict observation's D_M is the Dict buffer
            raise ValueError(f"{path} does not hold a {expected.__name__} (this agent's D_M), got {type(buffer).__name__}")
        buffer.device = self.device
        self.model_buffer = buffer

    # ------------------------------------------------------------------ the Dyna loop (Table I)
    def _on_step(self) -> None:
        """Called by SB3 after every real env step: refit the ensemble and inject rollouts."""
        super()._on_step()
        if self.num_timesteps < self.learning_starts:
            return
        self._steps_since_model_fit += self.n_envs
        self._steps_since_rollouts += self.n_envs
        refit = not self._model_fitted or self._steps_since_model_fit >= self.model_train_freq
        inject = self._steps_since_rollouts >= self.rollout_freq
        if refit or inject:
            with self._model_draws():
                if refit:
                    self.fit_model()
                if inject:
                    self.inject_rollouts()

    def virtual_novelty(self) -> VirtualNovelty | None:
        """The NGU term virtual transitions get (``novelty_reward="recompute"`` and an NGU wrapper in the env), or None."""
        if self.novelty_reward != "recompute" or self.env is None:
            return None
        if self._novelty_source is None or self._novelty_source[0] is not self.env:  # looked up again after set_env
            self._novelty_source = (self.env, VirtualNovelty.from_vec_env(self.env, self.device))
        return self._novelty_source[1]

    def _store_transition(self, replay_buffer: ReplayBuffer, buffer_action: np.ndarray, new_obs: Any, reward: np.ndarray,
                          dones: np.ndarray, infos: list[dict[str, Any]]) -> None:  # fmt: skip
        record_novelty(replay_buffer, infos)  # the NGU term of this row, at buffer.pos before SB3 writes it
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """SAC's update (eqs. 9-10) on batches mixing D_E and D_M at ``real_ratio`` (Table I line 13)."""
        started = time.perf_counter()
        real_buffer = self.replay_buffer
        sampler = MixedSampler(real_buffer, self.model_buffer, self.real_ratio, self.mixing, self._mixing_rng)
        self.replay_buffer = sampler  # type: ignore[assignment]  # SAC.train only calls .sample()
        try:
            super().train(gradient_steps, batch_size)
        finally:
            self.replay_buffer = real_buffer
        self.time_spent["sac_updates"] += time.perf_counter() - started
        self.logger.record("train/real_fraction", sampler.real_rows / max(1, sampler.real_rows + sampler.virtual_rows))
        self.logger.record("time/sac_updates_s", self.time_spent["sac_updates"])

    def learn(
        self: SelfUAMBRLSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "UAMBRLSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfUAMBRLSAC:
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)
