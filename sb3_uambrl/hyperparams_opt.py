"""Optuna samplers for rl-zoo3's ``-optimize`` (registered by :func:`sb3_uambrl.zoo.register`).

rl-zoo3 builds each trial's model from the YAML entry of the env id updated with what the sampler
returns (``ExperimentManager.objective``). Its own off-policy sampler returns a fresh
``policy_kwargs`` (``convert_offpolicy_params``), which would drop the CnnPolicy settings of the
driving entries. The UA-MBRL sampler below samples only UA-MBRL's own knobs and never returns
``policy``, ``policy_kwargs`` or any SAC setting, so the YAML's SAC and policy settings (learning
rate, entropy coefficient, Table III values, CNN) are those of every trial.

Each sampler comes with a converter from optuna's flat ``trial.params`` to constructor arguments;
rl-zoo3 uses it when a study's trial is loaded back (``--storage ... --study-name ... --trial-id``).
"""

from __future__ import annotations

from typing import Any

import optuna

from sb3_uambrl.uambrl.arguments import migrate_arguments

#: rollouts started per env step (``n_rollouts / rollout_freq``; MBPO uses 400)
ROLLOUTS_PER_STEP = [1, 4, 10, 40]
#: env steps between rollout injections
ROLLOUT_FREQ = [1, 10, 50]
#: env steps between ensemble refits (Table I line 3; MBPO: 250)
MODEL_TRAIN_FREQ = [100, 250, 500, 1000]


def convert_uambrl_sac_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn the flat optuna parameters of :func:`sample_uambrl_sac_params` into UAMBRLSAC arguments.

    ``rollouts_per_step`` becomes ``n_rollouts = max(1, round(rollouts_per_step * rollout_freq))``;
    the other parameters are constructor arguments already (a 0.1 study's ``model_epochs`` moves into
    ``model_fit_kwargs``, :func:`~sb3_uambrl.uambrl.arguments.migrate_arguments`).

    :param sampled_params: ``trial.params`` of a UA-MBRL trial
    :return: keyword arguments of :class:`~sb3_uambrl.UAMBRLSAC`
    """
    hyperparams = migrate_arguments(sampled_params)
    rollouts_per_step = hyperparams.pop("rollouts_per_step", None)
    if rollouts_per_step is not None:
        hyperparams["n_rollouts"] = max(1, int(round(float(rollouts_per_step) * int(hyperparams["rollout_freq"]))))
    return hyperparams


def sample_uambrl_sac_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
    """Sample UA-MBRL's own hyperparameters (rl-zoo3's sampler signature).

    Searched: ``k_base`` and ``omega`` of eq. (18), ``real_ratio`` (share of D_E in a SAC batch),
    rollouts per env step and ``rollout_freq`` (hence ``n_rollouts``), and the refit cadence
    (``model_train_freq``). Everything else, the policy, its ``policy_kwargs`` and the grouped dicts
    (``model_fit_kwargs``, which rl-zoo3 would replace whole) included, comes from the YAML entry.

    :param trial: the optuna trial
    :param n_actions: action dimension (unused; part of rl-zoo3's signature)
    :param n_envs: number of envs (unused)
    :param additional_args: rl-zoo3's extra arguments (unused)
    :return: keyword arguments of :class:`~sb3_uambrl.UAMBRLSAC`
    """
    params = {
        "k_base": trial.suggest_float("k_base", 1.0, 10.0),
        "omega": trial.suggest_float("omega", 1.0, 100.0, log=True),
        "real_ratio": trial.suggest_float("real_ratio", 0.05, 0.95),
        "rollouts_per_step": trial.suggest_categorical("rollouts_per_step", ROLLOUTS_PER_STEP),
        "rollout_freq": trial.suggest_categorical("rollout_freq", ROLLOUT_FREQ),
        "model_train_freq": trial.suggest_categorical("model_train_freq", MODEL_TRAIN_FREQ),
    }
    hyperparams = convert_uambrl_sac_params(params)
    trial.set_user_attr("n_rollouts", hyperparams["n_rollouts"])  # shown with the trial in optuna's tools
    return hyperparams
