"""Rollouts that eq. (18) gives no step are counted apart from rollouts cut mid-way, and UAMBRLSAC warns
once when injections keep storing nothing."""

from __future__ import annotations

import warnings

import sb3_uambrl  # noqa: F401
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.uambrl.injection import EMPTY_INJECTIONS_WARNING

#: Pendulum with injections every 2 steps from the first, never a second refit
TINY = dict(
    policy="MlpPolicy",
    env="Pendulum-v1",
    learning_starts=20,
    batch_size=16,
    n_rollouts=4,
    rollout_freq=2,
    model_train_freq=1000,
    model_fit_kwargs={"max_gradient_steps": 2},
)


def test_zero_horizon_rollouts_are_counted_and_warned_about_once():
    # omega so large that any sigma^2 > 0 gives k* = 0 (eq. 18)
    model = UAMBRLSAC(
        **TINY,
        omega=1e9,
        uncertainty="disagreement",
        seed=0,
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(20 + 2 * (EMPTY_INJECTIONS_WARNING + 5))
    counts = model.counts
    assert counts["virtual_transitions"] == 0 and counts["rollouts"] > EMPTY_INJECTIONS_WARNING * 4
    assert counts["zero_horizon"] == counts["rollouts"] and counts["truncated_uncertainty"] == 0
    messages = [str(w.message) for w in caught if "stored no virtual transition" in str(w.message)]
    assert len(messages) == 1 and "uncertainty='disagreement'" in messages[0]


def test_a_model_that_stores_data_does_not_warn():
    model = UAMBRLSAC(
        **TINY,
        rollout_horizon=1,
        seed=0,
    )
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(20 + 2 * (EMPTY_INJECTIONS_WARNING + 5))
    assert model.counts["virtual_transitions"] > 0 and model.counts["zero_horizon"] == 0
    assert not [w for w in caught if "stored no virtual transition" in str(w.message)]
