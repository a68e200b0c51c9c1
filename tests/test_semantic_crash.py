"""The driving scenarios' crash, read from the semantic frame (sb3_uambrl/envs/semantic_crash.py), and
its use as UAMBRLSAC's termination_fn (by import path, as the driving YAML names it)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.envs.semantic_crash import semantic_crash
from sb3_uambrl.envs.semantic_view import GRAY

PATH = "sb3_uambrl.envs.semantic_crash.semantic_crash"


def drive(env_id: str, steering: float, config: dict | None = None) -> list[tuple[np.ndarray, dict]]:
    env = gym.make(env_id, config=config or {})
    obs, _ = env.reset(seed=0)
    frames = [(obs["image"], {"crashed": False})]
    for _ in range(600):
        obs, _, terminated, truncated, info = env.step(np.array([steering], dtype=np.float32))
        frames.append((obs["image"], info))
        if terminated or truncated:
            break
    return frames


def flags(frames: list[tuple[np.ndarray, dict]]) -> np.ndarray:
    images = th.as_tensor(np.stack([image for image, _ in frames])).float()
    return semantic_crash(None, None, {"image": images}).numpy()


@pytest.mark.parametrize(
    "env_id, steering, config",
    [
        ("uambrl/Urban-v0", 0.0, {"pedestrians": []}),  # into the first parked car
        ("uambrl/Straight-v0", -1.0, None),  # off the road to the left
        ("uambrl/Straight-v0", 1.0, None),  # and to the right
    ],
)
def test_the_crash_frame_is_flagged_and_the_drive_before_it_is_not(env_id, steering, config):
    frames = drive(env_id, steering, config)
    assert frames[-1][1]["crashed"]
    flagged = flags(frames)
    assert flagged[-1]
    assert not flagged[:-2].any()  # at most the step before the crash looks like contact too


def test_a_clean_drive_is_never_flagged():
    frames = drive("uambrl/Straight-v0", 0.0)
    assert not frames[-1][1]["crashed"] and len(frames) > 100
    assert not flags(frames).any()


def test_contact_needs_a_contact_class_next_to_the_ego():
    frame = np.full((1, 1, 64, 64), GRAY["road"], dtype=np.float32)
    frame[0, 0, 50:58, 30:34] = GRAY["ego"]
    assert not semantic_crash(None, None, th.as_tensor(frame))[0]  # a Box observation works too
    for name, expected in (
        ("lane_marking", False),
        ("boundary", False),
        ("vehicle", True),
        ("off_road", True),
        ("pedestrian", True),
    ):
        touching = frame.copy()
        touching[0, 0, 49, 31] = GRAY[name]  # the row just above the ego
        apart = frame.copy()
        apart[0, 0, 47, 31] = GRAY[name]  # two rows above: no contact
        assert bool(semantic_crash(None, None, th.as_tensor(touching))[0]) is expected, name
        assert not semantic_crash(None, None, th.as_tensor(apart))[0], name
    assert not semantic_crash(None, None, th.zeros(1, 1, 64, 64))[0]  # no ego pixels: no crash


def test_contact_classes_pick_which_contact_counts():
    frame = np.full((1, 1, 64, 64), GRAY["road"], dtype=np.float32)
    frame[0, 0, 50:58, 30:34] = GRAY["ego"]
    frame[0, 0, 49, 31] = GRAY["vehicle"]
    image = th.as_tensor(frame)
    assert semantic_crash(None, None, image, contact_classes=("vehicle",))[0]
    assert not semantic_crash(None, None, image, contact_classes=("off_road", "pedestrian"))[0]
    for bad in ((), ("boundary",)):
        with pytest.raises(ValueError, match="contact_classes"):
            semantic_crash(None, None, image, contact_classes=bad)


def save_and_path(model: UAMBRLSAC) -> str:
    import tempfile

    path = f"{tempfile.mkdtemp()}/agent.zip"
    model.save(path)
    return path


def test_termination_fn_by_import_path_keeps_the_terminal_reward_head():
    model = UAMBRLSAC(
        "CnnPolicy", "uambrl/Urban-v0", termination_fn=PATH, ensemble_size=2, buffer_size=100, learning_starts=10, batch_size=8
    )
    assert model.termination_fn is semantic_crash
    assert model.ensemble.learn_termination  # its second output prices the steps semantic_crash ends
    loaded = UAMBRLSAC.load(save_and_path(model), env=model.env, termination_fn=PATH)  # rl-zoo3's -i passes YAML keys
    assert loaded.termination_fn is semantic_crash
    with pytest.raises(ValueError, match="importable"):
        UAMBRLSAC("CnnPolicy", "uambrl/Urban-v0", termination_fn="sb3_uambrl.envs.no_such_function", ensemble_size=2)
