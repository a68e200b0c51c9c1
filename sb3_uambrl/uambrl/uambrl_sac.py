"""UA-MBRL: uncertainty-aware model-based SAC (Wu, Huang, Lv; Sec. IV, Table I)."""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import io
import json
import math
import pathlib
import time
import warnings
import zipfile
from collections.abc import Iterator
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, is_image_space
from stable_baselines3.common.save_util import load_from_pkl, open_path, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule, TrainFrequencyUnit
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecFrameStack, unwrap_vec_wrapper
from stable_baselines3.sac.policies import SACPolicy

from sb3_uambrl.models.ensemble_training import TransitionData, draw_bootstrap_counts, fit_ensemble, select_rows
from sb3_uambrl.models.error_model import ErrorModel, error_model_settings, out_of_bag_targets
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel
from sb3_uambrl.models.vector_ensemble import VectorEnsembleModel
from sb3_uambrl.uambrl import real_rows
from sb3_uambrl.uambrl.arguments import (
    RENAMED,
    check_model_fit,
    check_top_level,
    check_uncertainty,
    check_virtual_data,
    group_settings,
    refuse_renamed,
)
from sb3_uambrl.uambrl.calibration import Calibration, calibrate
from sb3_uambrl.uambrl.mixed_sampler import MixedSampler
from sb3_uambrl.uambrl.model_buffer import DictModelReplayBuffer, ModelReplayBuffer, to_numpy
from sb3_uambrl.uambrl.multistep_error import MultistepError, multistep_error, out_of_bag_run_targets, real_runs, step_calibration
from sb3_uambrl.uambrl.policies import PaperCnnPolicy
from sb3_uambrl.uambrl.rollouts import FrameRule, HeldFrames, TerminationFn, Truncation, finite_rows, generate_rollouts
from sb3_uambrl.uambrl.virtual_novelty import VirtualNovelty, record_novelty, rewards_without_novelty

SelfUAMBRLSAC = TypeVar("SelfUAMBRLSAC", bound="UAMBRLSAC")


def _require(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _open_saved_zip(path: str | pathlib.Path | io.BufferedIOBase) -> io.BufferedIOBase:
    """SB3's ``open_path`` (``path``, else ``path.zip``), with a missing file reported as the user wrote it
    (SB3 names only the ``.zip`` it tried last: ``nope.zip.zip``)."""
    try:
        return open_path(path, "r", verbose=0, suffix="zip")
    except FileNotFoundError as error:
        tried = "" if str(path).endswith(".zip") else f" (nor {path}.zip)"
        raise FileNotFoundError(f"UAMBRLSAC.load: no such file: {path}{tried}") from error


def _require_ensemble_in_zip(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """Refuse a zip without ``ensemble.pth`` (a plain SAC's) with a message that says how to go on,
    and a missing or unreadable file with a message that names it; return its saved attributes (SB3's
    ``data`` JSON, values as stored)."""
    file = _open_saved_zip(path)
    position = file.tell() if isinstance(path, io.BufferedIOBase) else None
    try:
        with zipfile.ZipFile(file) as archive:
            names = archive.namelist()
            saved = json.loads(archive.read("data")) if "data" in names else {}
    except zipfile.BadZipFile as error:  # truncated (an interrupted save or copy) or not a zip at all
        raise ValueError(f"{getattr(file, 'name', path)} is not a readable zip file ({error}): it is truncated or "
                         "was not written by save()") from error
    finally:
        if position is None:
            file.close()
        else:
            file.seek(position)
    if "ensemble.pth" not in names:
        raise ValueError(
            f"{path} was not saved by UAMBRLSAC: it has no environment-model ensemble (ensemble.pth; found "
            f"{sorted(n for n in names if n.endswith('.pth'))}). A SAC zip loads with SAC.load; to continue it "
            "with UA-MBRL, start a new UAMBRLSAC from its policy: sac = SAC.load(path); "
            "model = UAMBRLSAC(type(sac.policy), env, policy_kwargs=sac.policy_kwargs); "
            "model.policy.load_state_dict(sac.policy.state_dict())"
        )
    return saved


def legacy_grouped_arguments(saved: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The grouped dicts of a zip saved by 0.1 (flat attributes, no dicts), from its saved attribute values."""
    groups: dict[str, dict[str, Any]] = {}
    for name, (group, key) in RENAMED.items():
        if group != "model_kwargs" and group not in saved and isinstance(saved.get(name), (int, float, str, type(None))):
            groups.setdefault(group, {})[key] = saved[name]
    return groups


def has_image(observation_space: spaces.Space) -> bool:
    """Whether the space is an image or a Dict holding one (:class:`ImageEnsembleModel`'s domain)."""
    subspaces = observation_space.spaces.values() if isinstance(observation_space, spaces.Dict) else [observation_space]
    return any(is_image_space(space, check_channels=False) for space in subspaces)


def check_policy_fits_observations(policy: str | type[BasePolicy], observation_space: spaces.Space) -> None:
    """SB3's check that ``UAMBRLSAC`` skips by resolving policy strings itself: ``"MlpPolicy"`` cannot read a
    Dict (it would crash in the first update), so refuse it naming the policy that can.

    :param policy: the ``policy`` argument as given (a class is the user's choice and is not checked)
    :param observation_space: the env's observation space
    """
    if policy != "MlpPolicy" or not isinstance(observation_space, spaces.Dict):
        return
    refused = f'"MlpPolicy" cannot read a Dict observation space (got {observation_space}): '
    if not has_image(observation_space):
        raise ValueError(refused + 'use "MultiInputPolicy" (SB3\'s CombinedExtractor), or wrap the env in gymnasium\'s '
                         'FlattenObservation and keep "MlpPolicy"')
    use = '"MultiInputPolicy" (SB3\'s CombinedExtractor)'
    if "image" in observation_space.spaces:
        use += ' or "CnnPolicy" (the paper\'s networks, Tables II-III, which read its "image" key)'
    raise ValueError(refused + f"use {use}")


def resolve_termination_fn(termination_fn: TerminationFn | str | None, env: Any = None) -> TerminationFn | None:
    """A ``termination_fn`` given as a string -> the function: an import path (``"package.module.function"``),
    or the name of an env method that builds the env's own rule (``"footprint_crash"``, the driving envs'),
    read from the first env of ``env`` (a loaded agent without an env keeps its saved rule)."""
    if termination_fn is None or callable(termination_fn):
        return termination_fn
    name = str(termination_fn)
    if "." not in name and ":" not in name:
        _require(env is not None, f"termination_fn {name!r} names an env method: it needs an env to read the rule from")
        try:
            function = env.env_method(name, indices=0)[0]
        except AttributeError as error:
            raise ValueError(f"termination_fn {name!r} is neither an import path nor a method of the env ({error})") from error
        _require(callable(function), f"the env's {name}() returned {function!r}, not a termination function")
        return function
    module_name, _, attribute = name.replace(":", ".").rpartition(".")
    try:
        function = getattr(importlib.import_module(module_name), attribute)
    except (ImportError, AttributeError, ValueError) as error:
        raise ValueError(f"termination_fn {termination_fn!r} is not an importable function ({error})") from error
    _require(callable(function), f"termination_fn {termination_fn!r} is not callable")
    return function


#: consecutive injections without a virtual transition before UAMBRLSAC warns (once)
EMPTY_INJECTIONS_WARNING = 10


class UAMBRLSAC(SAC):
    """Uncertainty-aware model-based SAC (UA-MBRL).

    "Uncertainty-Aware Model-Based Reinforcement Learning with Application to Autonomous Driving",
    Wu, Huang, Lv (IEEE T-IV, 2022). SAC (Sec. IV-A) plus an ensemble of action-conditioned environment
    models (Sec. III) trained on the real buffer D_E, whose rollouts fill a second buffer D_M of virtual
    transitions; each rollout's length follows the ensemble's uncertainty at its start state (eq. 18),
    and a running rollout stops at the first step whose uncertainty passes a threshold (Table I).

    The uncertainty sigma^2 of eqs. (16-18) is measured on standardised model outputs (each predicted
    state change and the reward divided by its std in D_E, then averaged over outputs). Raw disagreement
    is not error (untrained members agree while all being wrong), so by default (``uncertainty=
    "calibrated"``) sigma^2 is scaled after every refit by holdout error / holdout disagreement
    (:mod:`sb3_uambrl.uambrl.calibration`): its mean is then the model's squared error in data-std
    units, k* (eq. 18) is 0 for a model no better than the data's mean and reaches ``k_base`` as the
    error vanishes, with the same ``k_base``/``omega`` on every task. ``uncertainty="disagreement"`` is
    the paper's raw eq. (16). A global factor cannot change which transitions look uncertain, and the
    disagreement ranks the error poorly (most of the error is shared by the members);
    ``uncertainty="error_model"`` predicts the error itself from the state, action and eq. (16) with a
    small MLP fitted to out-of-bag errors (:mod:`sb3_uambrl.models.error_model`), calibrated the same way.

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
    #: log the k-step error of the rollouts truncation keeps at each refit (agents without rollouts: False)
    measures_rollout_error: ClassVar[bool] = True
    ensemble: th.nn.Module
    model_optimizer: th.optim.Optimizer
    error_model: ErrorModel | None  # uncertainty="error_model" only
    error_model_optimizer: th.optim.Optimizer | None
    model_buffer: ModelReplayBuffer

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
                        model_buffer_size, virtual_image, rollout_start_window, model_kwargs.get("seed"))
        policy_name = policy  # SB3's Dict check reads the string, resolved here before SAC sees it
        if isinstance(policy, str):  # resolve here: SB3 refuses the string "CnnPolicy" for Dict observations
            policy = self._get_policy_from_name(policy)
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
        self.counts = {"virtual_transitions": 0, "rollouts": 0, "zero_horizon": 0, "truncated_uncertainty": 0,
                       "nonfinite_dropped": 0, "terminal": 0}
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

    def _make_ensemble(self) -> th.nn.Module:
        model_class = self.model_class
        kwargs = {"learn_termination": self.termination_fn is None}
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
        kwargs.update({key: value for key, value in self.model_kwargs.items() if key != "seed"})  # seed: _model_seed
        model = model_class(self.observation_space, self.action_space, ensemble_size=self.ensemble_size, seed=self._model_seed, **kwargs)
        return model.to(self.device)

    def _setup_model(self) -> None:
        # load() sets saved and keyword attributes after __init__: checked and resolved here too
        self.termination_fn = resolve_termination_fn(self.termination_fn, self.env)
        self._resolve_grouped_arguments()
        self._novelty_source = None
        self.virtual_novelty()  # a SubprocVecEnv with an NGU wrapper is refused here
        super()._setup_model()
        with th.random.fork_rng(devices=self._generator_devices()):  # members seed themselves; SAC's stream stays
            self.ensemble = self._make_ensemble()
        _require(self.virtual_image != "held" or getattr(self.ensemble, "can_hold_frames", False),
                 "virtual_image='held' needs a Dict observation with image and vector keys (the driving envs'): the "
                 f"held frames stay fixed, so only the vector keys can change; got {self.observation_space}")
        _require(getattr(self.ensemble, "image_head", True) or self.virtual_image == "ego_motion",
                 f"an image model without a decoder (image_head=False) needs virtual_image='ego_motion', which draws the "
                 f"virtual frames itself; virtual_image={self.virtual_image!r} stores or reads the decoder's frame")
        if self.virtual_image == "ego_motion":
            self._read_ego_motion_frames()
        self.model_optimizer = th.optim.Adam(self.ensemble.parameters(), lr=self.model_learning_rate)
        self._make_error_model()
        buffer_class = DictModelReplayBuffer if isinstance(self.observation_space, spaces.Dict) else ModelReplayBuffer
        self.model_buffer = buffer_class(
            self.model_buffer_size, self.observation_space, self.action_space, device=self.device, handle_timeout_termination=False
        )
        # persistent bootstraps and holdout, one entry per slot of D_E (see models/ensemble_training.py)
        rng = np.random.default_rng(self._model_seed)
        n_slots = self.replay_buffer.buffer_size * self.n_envs
        self._bootstrap_counts = draw_bootstrap_counts(rng, n_slots, self.ensemble_size)
        self._holdout_slots = rng.random(n_slots) < self.model_holdout_ratio
        threshold = self.uncertainty_threshold
        if threshold is None:
            # eq. (18) rounds k* to 0 above (k_base - 0.5) / omega: a running rollout stops where a new one would not start
            adaptive = self.rollout_horizon == "adaptive" and self.omega > 0
            threshold = max(self.k_base - 0.5, 0.0) / self.omega if adaptive else math.inf
        self._truncation = Truncation(
            self.rollout_horizon, self.k_base, self.omega, self.k_max, threshold, self.uncertainty_calibration, self.error_model,
            None if self.step_uncertainty_calibration is None else tuple(self.step_uncertainty_calibration),
        )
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

    def _read_ego_motion_frames(self) -> None:
        """The env's ego-motion frame rule (a loaded agent without an env keeps its saved one)."""
        if self.env is not None:
            try:
                self.ego_motion_frames = self.env.env_method("ego_motion_frames", indices=0)[0]
            except AttributeError as error:
                raise ValueError("virtual_image='ego_motion' needs an env with an ego_motion_frames() method "
                                 f"(the driving envs' UrbanDrivingEnv): {error}") from error
        _require(self.ego_motion_frames is not None, "virtual_image='ego_motion' needs an env to read the ego-motion frame rule from")
        self.ego_motion_frames.check_space(self.observation_space)

    @property
    def virtual_frames(self) -> FrameRule | None:
        """The virtual frame rule of rollouts and k-step measurements (``virtual_image``); None: the decoder's."""
        if self.virtual_image == "held":
            return HeldFrames()
        return self.ego_motion_frames if self.virtual_image == "ego_motion" else None

    def _bounds(self, space: spaces.Space) -> tuple[Any, Any] | None:
        """(low, high) tensors that virtual states are clipped to, per Box key of a Dict; images are kept in range by
        the model, discrete values are categories of their space by decoding (:mod:`~sb3_uambrl.models.observation_codec`)."""
        if isinstance(space, spaces.Dict):
            bounds = {key: self._bounds(subspace) for key, subspace in space.spaces.items()}
            bounds = {key: bound for key, bound in bounds.items() if bound is not None}
            if not bounds:
                return None
            return {key: bound[0] for key, bound in bounds.items()}, {key: bound[1] for key, bound in bounds.items()}
        if not isinstance(space, spaces.Box):
            return None
        return tuple(th.as_tensor(bound, dtype=th.float32, device=self.device) for bound in (space.low, space.high))

    def _make_error_model(self) -> None:
        """The error model and its optimiser with ``uncertainty="error_model"``, else ``None``; its weights
        drawn from a generator of their own, so the rest of the setup draws what it would without it."""
        self.error_model, self.error_model_optimizer = None, None
        if self.uncertainty != "error_model":
            return
        settings = error_model_settings(self.error_model_kwargs)
        with th.random.fork_rng(devices=[]):
            th.manual_seed(self._model_seed + 2)
            self.error_model = ErrorModel(self.observation_space, get_action_dim(self.action_space), settings["hidden_sizes"],
                                          settings["pooled_size"], settings["horizon"]).to(self.device)
        self.error_model.eval()
        self.error_model_optimizer = th.optim.Adam(self.error_model.parameters(), lr=settings["learning_rate"])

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
             **kwargs: Any) -> UAMBRLSAC:
        """SB3's ``load``, after checking that the zip was saved by UAMBRLSAC (it holds the ensemble); a zip saved by
        0.1 gets its flat model settings as 0.2's grouped dicts. A dict given here replaces the saved one whole."""
        for group, values in legacy_grouped_arguments(_require_ensemble_in_zip(path)).items():
            kwargs.setdefault(group, values)  # a 0.1 zip: its flat settings, as 0.2's dicts
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        for group in model.model_optimizer.param_groups:  # the saved optimiser's state holds the saved rate
            group["lr"] = model.model_learning_rate
        return model

    def save_model_buffer(self, path: str) -> None:
        """Save D_M (left out of ``save()``'s zip) to a pickle file, like ``save_replay_buffer``."""
        save_to_pkl(path, self.model_buffer, self.verbose)

    def load_model_buffer(self, path: str) -> None:
        """Load D_M saved by :meth:`save_model_buffer`."""
        buffer = load_from_pkl(path, self.verbose)
        if not isinstance(buffer, ModelReplayBuffer):
            raise ValueError(f"{path} does not hold a ModelReplayBuffer")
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
                          dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        record_novelty(replay_buffer, infos)  # the NGU term of this row, at buffer.pos before SB3 writes it
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)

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
                self.ensemble, self.replay_buffer, self._truncation, self.model_noise_std, max_steps=self._truncation.max_steps,
                rng=np.random.default_rng(self._model_seed + self.model_fits), start_slots=holdout if len(holdout) else None,
                device=self.device, observation_bounds=self._observation_bounds, rewards=self.model_rewards(),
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
            self.logger.record("model/predicted_error" if self.error_model is not None else "model/disagreement", calibration.disagreement)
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
        if self.error_model.horizon > 1:  # k-step targets along the runs of D_E that start at these rows
            features, log_errors = out_of_bag_run_targets(self.ensemble, self.error_model, self.replay_buffer, slots[rows],
                                                          self._bootstrap_counts[slots][rows], self.model_noise_std**2,
                                                          self.model_rewards(), self._observation_bounds, frames=self.virtual_frames)
        else:
            features, log_errors = out_of_bag_targets(self.ensemble, self.error_model, data.select(th.as_tensor(rows, device=self.device)),
                                                      self._bootstrap_counts[slots][rows], self.model_noise_std**2)
        self.logger.record("model/error_model_rows", len(log_errors))
        if len(log_errors) == 0:  # no member left any of these rows out (tiny D_E): the model stays as it is
            return
        self.error_model.train()
        loss = self.error_model.fit(self.error_model_optimizer, features, log_errors, settings["gradient_steps"],
                                    settings["batch_size"], rng)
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
        calibration = calibrate(self.ensemble, data.select(th.as_tensor(rows, device=self.device)), self.model_noise_std**2,
                                error_model=self.error_model)
        if self.uncertainty != "disagreement":
            self.uncertainty_calibration = calibration.factor
            self._truncation = dataclasses.replace(self._truncation, scale=calibration.factor)
        if self.error_model is not None and self.error_model.horizon > 1:  # a factor per open-loop step
            continuing = rows[data.terminals.cpu().numpy().reshape(-1)[rows] < 0.5]
            runs = real_runs(self.replay_buffer, slots[continuing if len(continuing) else rows], self.error_model.horizon,
                             self.device, self.model_rewards())
            self.step_uncertainty_calibration = step_calibration(self.ensemble, self.error_model, runs, self.model_noise_std**2,
                                                                 self._observation_bounds, self.virtual_frames)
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
        if self.gradient_steps < 0 or self.train_freq.unit != TrainFrequencyUnit.STEP:
            updates_per_transition = 1.0  # SB3's gradient_steps=-1, or per-episode training: about one per step
        else:
            updates_per_transition = self.gradient_steps / (self.train_freq.frequency * self.n_envs)
        return max(1, math.ceil(self.model_train_freq * updates_per_transition))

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
            self.ensemble, self.rollout_start_states(), self._rollout_action, self._truncation, self.model_noise_std,
            self._observation_bounds, self.termination_fn, reward_term=novelty, frames=self.virtual_frames,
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
            "k_star": rollouts.start_horizons, "start_sigma2": rollouts.start_sigma2,
            "lengths": rollouts.lengths, "cut_by_uncertainty": rollouts.n_uncertain, "terminal": rollouts.n_terminal,
        }
        record = self.logger.record
        record("uambrl/k_star_mean", float(rollouts.start_horizons.mean()))
        record("uambrl/k_star_min", int(rollouts.start_horizons.min()))
        record("uambrl/k_star_max", int(rollouts.start_horizons.max()))
        finite_sigma2 = rollouts.start_sigma2[np.isfinite(rollouts.start_sigma2)]
        record("uambrl/sigma2_start_mean", float(finite_sigma2.mean()) if len(finite_sigma2) else math.nan)
        record("uambrl/rollout_length_mean", float(rollouts.lengths.mean()))
        if novelty is not None:  # eq. (26) of the stored virtual next states next to the real ones' recent terms
            stored = novelty(rollouts.next_observations) if len(rollouts.rewards) else th.zeros(0)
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
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

