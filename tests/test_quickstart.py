"""The README's main job trains the model the driving YAML ships."""

from __future__ import annotations

import gymnasium as gym

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.quickstart import build_agent, yaml_model_settings


def test_quickstart_builds_the_yamls_driving_model():
    settings = yaml_model_settings("uambrl/Urban-v0")
    assert settings["virtual_image"] == "ego_motion" and settings["model_kwargs"] == {"image_head": False}
    assert yaml_model_settings("Pendulum-v1") == {}  # an entry without model keys adds none
    assert yaml_model_settings("CartPole-v1") == {}  # no entry: the library's defaults
    model = build_agent(gym.make("uambrl/Urban-v0"), "uambrl/Urban-v0", seed=0)
    assert model.virtual_image == "ego_motion" and not model.ensemble.image_head
    assert model.model_train_freq == settings["model_train_freq"] and callable(model.termination_fn)
    assert (model.rollout_horizon, model.rollout_start_window) == (settings["rollout_horizon"], settings["rollout_start_window"])


def test_the_closing_lines_say_what_to_expect_and_name_a_command_that_parses():
    import shlex

    from sb3_uambrl.quickstart import NEXT_STEPS
    from sb3_uambrl.zoo import check_command_line, prepare_argv

    text = NEXT_STEPS.format(env="uambrl/Urban-v0", steps=2000)
    assert "2000 steps teach the loop" in text and "same crash" in text
    command = shlex.split(text.strip().splitlines()[-1])
    assert command[0] == "sb3-uambrl-train"
    check_command_line("train", prepare_argv("train", command[1:]))  # rl-zoo3's options, a registered env id
