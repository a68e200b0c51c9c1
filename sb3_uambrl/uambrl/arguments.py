"""UAMBRLSAC's own arguments: the grouped dicts, their defaults and checks, and the 0.1 names they replace.

The top-level arguments are the knobs the paper names or a shipped YAML sets; the details live in three
dicts, reached from YAML the way SB3's ``policy_kwargs`` and ``replay_buffer_kwargs`` are:

* ``model_fit_kwargs``: how each refit trains the ensemble (eq. 4; Table III's model learning rate and batch);
* ``uncertainty_kwargs``: the rest of eqs. (16-18): the members' fixed output std (eqs. 2-3, the aleatoric
  term of eq. 16), the clip of k*, the per-step threshold, and the error model of ``uncertainty="error_model"``;
* ``virtual_data_kwargs``: how virtual transitions enter SAC's batches and what reward they carry.

``model_kwargs["seed"]`` seeds the model's own streams (0.1's ``model_seed``).
"""

from __future__ import annotations

import importlib
import math
from typing import Any, cast

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space

from sb3_uambrl.models.error_model import error_model_settings
from sb3_uambrl.uambrl.mixed_sampler import MIXING_RULES
from sb3_uambrl.uambrl.rollouts import TerminationFn
from sb3_uambrl.uambrl.virtual_novelty import NOVELTY_REWARD_MODES

#: sigma^2 of eqs. (17-18): calibrated to the holdout error (default), the paper's raw disagreement, or
#: an explicit error model's prediction, calibrated the same way (sb3_uambrl/models/error_model.py)
UNCERTAINTY_MODES = ("calibrated", "disagreement", "error_model")
#: what a virtual observation's image keys hold: the decoder's frame (Table I) or the start frame (ours)
VIRTUAL_IMAGES = ("predicted", "held", "ego_motion")

#: ``model_fit_kwargs``: each refit (eq. 4); Table III's model learning rate 5e-4 and batch 128
MODEL_FIT_DEFAULTS: dict[str, Any] = {
    "learning_rate": 5e-4,
    "batch_size": 128,
    "epochs": 50,
    "holdout_ratio": 0.1,
    "patience": 5,
    "max_gradient_steps": "auto",
    "warmup_gradient_steps": None,
    "diagnostics_freq": 1,
}
#: ``uncertainty_kwargs``: ``error_model`` holds the error model's own settings (ERROR_MODEL_DEFAULTS)
UNCERTAINTY_DEFAULTS: dict[str, Any] = {"noise_std": 0.01, "k_max": 10, "threshold": None, "error_model": None}
#: ``virtual_data_kwargs``
VIRTUAL_DATA_DEFAULTS: dict[str, Any] = {"mixing": "proportional", "novelty_reward": "recompute"}
GROUP_DEFAULTS = {
    "model_fit_kwargs": MODEL_FIT_DEFAULTS,
    "uncertainty_kwargs": UNCERTAINTY_DEFAULTS,
    "virtual_data_kwargs": VIRTUAL_DATA_DEFAULTS,
}

#: 0.1's top-level names -> (their dict in 0.2, the key there)
RENAMED: dict[str, tuple[str, str]] = {
    "model_learning_rate": ("model_fit_kwargs", "learning_rate"),
    "model_batch_size": ("model_fit_kwargs", "batch_size"),
    "model_epochs": ("model_fit_kwargs", "epochs"),
    "model_holdout_ratio": ("model_fit_kwargs", "holdout_ratio"),
    "model_patience": ("model_fit_kwargs", "patience"),
    "model_max_gradient_steps": ("model_fit_kwargs", "max_gradient_steps"),
    "model_warmup_gradient_steps": ("model_fit_kwargs", "warmup_gradient_steps"),
    "model_noise_std": ("uncertainty_kwargs", "noise_std"),
    "k_max": ("uncertainty_kwargs", "k_max"),
    "uncertainty_threshold": ("uncertainty_kwargs", "threshold"),
    "error_model_kwargs": ("uncertainty_kwargs", "error_model"),
    "mixing": ("virtual_data_kwargs", "mixing"),
    "novelty_reward": ("virtual_data_kwargs", "novelty_reward"),
    "model_seed": ("model_kwargs", "seed"),
}


def new_home(name: str) -> str:
    """Where a 0.1 argument lives now, e.g. ``model_fit_kwargs={"max_gradient_steps": ...}``."""
    group, key = RENAMED[name]
    return f"{group}={{{key!r}: ...}}"


def refuse_renamed(arguments: dict[str, Any]) -> None:
    """A ``TypeError`` for arguments UAMBRLSAC does not take, naming the new home of a 0.1 name."""
    if not arguments:
        return
    renamed = [f"{name} -> {new_home(name)}" for name in arguments if name in RENAMED]
    unknown = sorted(set(arguments) - set(RENAMED))
    if renamed:
        raise TypeError(
            f"UAMBRLSAC 0.2 moved these arguments: {'; '.join(renamed)} (CHANGELOG.md; "
            "sb3_uambrl.uambrl.arguments.migrate_arguments translates a 0.1 dict)"
        )
    raise TypeError(f"UAMBRLSAC got unexpected keyword arguments {unknown}")


def migrate_arguments(arguments: dict[str, Any]) -> dict[str, Any]:
    """A 0.1 argument dict (a YAML entry, a result file's recorded settings) in 0.2's names: each renamed
    key moved into its dict, merged with what that dict already holds (an explicit 0.2 key wins)."""
    out = {name: value for name, value in arguments.items() if name not in RENAMED}
    for name in arguments.keys() & RENAMED.keys():
        group, key = RENAMED[name]
        merged = dict(out.get(group) or {})
        merged.setdefault(key, arguments[name])
        out[group] = merged
    return out


def is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)


def group_settings(name: str, given: dict[str, Any] | None) -> dict[str, Any]:
    """The dict ``name`` with its defaults filled in; a ``ValueError`` names an unknown key."""
    defaults = GROUP_DEFAULTS[name]
    given = dict(given or {})
    unknown = sorted(set(given) - set(defaults))
    require(not unknown, f"unknown {name} keys {unknown}; known: {sorted(defaults)}")
    return {**defaults, **given}


def check_model_fit(settings: dict[str, Any]) -> None:
    """Raise a ``ValueError`` naming the first unusable ``model_fit_kwargs`` entry."""
    rate = settings["learning_rate"]
    require(is_finite_number(rate) and rate > 0, f"model_fit_kwargs['learning_rate'] must be > 0, got {rate!r}")
    for key in ("batch_size", "epochs", "patience", "diagnostics_freq"):
        require(
            is_int(settings[key]) and settings[key] >= 1, f"model_fit_kwargs[{key!r}] must be an int >= 1, got {settings[key]!r}"
        )
    ratio = settings["holdout_ratio"]
    require(is_finite_number(ratio) and 0.0 <= ratio < 1.0, f"model_fit_kwargs['holdout_ratio'] must be in [0, 1), got {ratio!r}")
    cap = settings["max_gradient_steps"]
    require(
        cap in (None, "auto") or (is_int(cap) and cap >= 1),
        f"model_fit_kwargs['max_gradient_steps'] must be 'auto', None or an int >= 1, got {cap!r}",
    )
    warmup = settings["warmup_gradient_steps"]
    require(
        warmup is None or (is_int(warmup) and warmup >= 1),
        f"model_fit_kwargs['warmup_gradient_steps'] must be None or an int >= 1, got {warmup!r}",
    )


def check_uncertainty(uncertainty: str, settings: dict[str, Any], rollout_horizon: str | int) -> None:
    """Raise a ``ValueError`` naming the first unusable ``uncertainty`` / ``uncertainty_kwargs`` entry."""
    require(
        uncertainty in UNCERTAINTY_MODES,
        f"uncertainty must be one of {UNCERTAINTY_MODES} ('calibrated': scaled to the holdout error; "
        f"'disagreement': the paper's raw eq. (16); 'error_model': a learned error predictor, calibrated), got {uncertainty!r}",
    )
    noise = settings["noise_std"]
    require(
        is_finite_number(noise) and noise >= 0, f"uncertainty_kwargs['noise_std'] must be a finite number >= 0, got {noise!r}"
    )
    require(
        is_int(settings["k_max"]) and settings["k_max"] >= 1,
        f"uncertainty_kwargs['k_max'] must be an int >= 1 (eq. 18), got {settings['k_max']!r}",
    )
    threshold = settings["threshold"]
    require(
        threshold is None or (is_finite_number(threshold) and threshold >= 0) or threshold == math.inf,
        f"uncertainty_kwargs['threshold'] must be None or a number >= 0, got {threshold!r}",
    )
    error_model = settings["error_model"]
    if error_model is not None and uncertainty != "error_model":
        raise ValueError(
            f"uncertainty_kwargs['error_model'] applies only with uncertainty='error_model', got uncertainty={uncertainty!r}"
        )
    if error_model_settings(error_model)["horizon"] > 1 and rollout_horizon != "adaptive":
        raise ValueError(
            "uncertainty_kwargs['error_model']['horizon'] > 1 sets the adaptive horizon from k-step errors; it "
            f"needs rollout_horizon='adaptive', got {rollout_horizon!r}"
        )


def check_virtual_data(settings: dict[str, Any]) -> None:
    """Raise a ``ValueError`` naming the first unusable ``virtual_data_kwargs`` entry."""
    require(
        settings["mixing"] in MIXING_RULES,
        f"virtual_data_kwargs['mixing'] must be one of {MIXING_RULES} (how batches split between D_E and D_M), "
        f"got {settings['mixing']!r}",
    )
    require(
        settings["novelty_reward"] in NOVELTY_REWARD_MODES,
        f"virtual_data_kwargs['novelty_reward'] must be one of {NOVELTY_REWARD_MODES} ('recompute': the NGU term of "
        f"virtual states from the live wrapper; 'model': predicted with the reward), got {settings['novelty_reward']!r}",
    )


def check_top_level(
    ensemble_size: int,
    real_ratio: float,
    k_base: float,
    omega: float,
    rollout_horizon: str | int,
    model_train_freq: int,
    rollout_freq: int,
    n_rollouts: int,
    model_buffer_size: int,
    virtual_image: str,
    rollout_start_window: int | None,
    model_seed: Any,
) -> None:
    """Raise a ``ValueError`` naming the first unusable top-level UA-MBRL argument."""
    require(
        is_int(ensemble_size) and ensemble_size >= 2,
        f"ensemble_size must be an int >= 2 (eq. 16 needs a variance), got {ensemble_size!r}",
    )
    require(is_finite_number(real_ratio) and 0.0 <= real_ratio <= 1.0, f"real_ratio must be in [0, 1], got {real_ratio!r}")
    for name, value in (("k_base", k_base), ("omega", omega)):
        require(is_finite_number(value) and value >= 0, f"{name} must be a finite number >= 0 (eq. 18), got {value!r}")
    require(
        rollout_horizon == "adaptive" or (is_int(rollout_horizon) and cast(int, rollout_horizon) >= 1),
        f"rollout_horizon must be 'adaptive' or an int >= 1 (use SAC for no rollouts), got {rollout_horizon!r}",
    )
    for name, value in (
        ("model_train_freq", model_train_freq),
        ("rollout_freq", rollout_freq),
        ("n_rollouts", n_rollouts),
        ("model_buffer_size", model_buffer_size),
    ):
        require(is_int(value) and value >= 1, f"{name} must be an int >= 1, got {value!r}")
    require(virtual_image in VIRTUAL_IMAGES, f"virtual_image must be one of {VIRTUAL_IMAGES}, got {virtual_image!r}")
    require(
        rollout_start_window is None or (is_int(rollout_start_window) and rollout_start_window >= 1),
        f"rollout_start_window must be None (uniform over D_E) or an int >= 1, got {rollout_start_window!r}",
    )
    require(
        model_seed is None or (is_int(model_seed) and model_seed >= 0),
        f"model_kwargs['seed'] must be None (the algorithm's seed) or an int >= 0, got {model_seed!r}",
    )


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
        raise ValueError(
            refused + "use \"MultiInputPolicy\" (SB3's CombinedExtractor), or wrap the env in gymnasium's "
            'FlattenObservation and keep "MlpPolicy"'
        )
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
        require(env is not None, f"termination_fn {name!r} names an env method: it needs an env to read the rule from")
        try:
            function = env.env_method(name, indices=0)[0]
        except AttributeError as error:
            raise ValueError(f"termination_fn {name!r} is neither an import path nor a method of the env ({error})") from error
        require(callable(function), f"the env's {name}() returned {function!r}, not a termination function")
        return function
    module_name, _, attribute = name.replace(":", ".").rpartition(".")
    try:
        function = getattr(importlib.import_module(module_name), attribute)
    except (ImportError, AttributeError, ValueError) as error:
        raise ValueError(f"termination_fn {termination_fn!r} is not an importable function ({error})") from error
    require(callable(function), f"termination_fn {termination_fn!r} is not callable")
    return function


def require(condition: bool, message: str) -> None:
    """A ``ValueError`` with ``message`` unless ``condition``: the constructor's and ``_setup_model``'s checks."""
    if not condition:
        raise ValueError(message)
