"""The image ensemble runs its members' convolutions one member at a time; that equals one grouped convolution."""

import gymnasium as gym
import pytest
import torch as th

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel, grouped_convolutions


@pytest.mark.parametrize("image_head", [True, False])
def test_member_by_member_equals_one_grouped_convolution(image_head, monkeypatch):
    space = gym.make("uambrl/Urban-v0").observation_space
    model = ImageEnsembleModel(space, gym.spaces.Box(-1, 1, (1,)), ensemble_size=3, seed=0, image_head=image_head)
    generator = th.Generator().manual_seed(0)
    shared = {
        "image": th.randint(0, 256, (6, 1, 64, 64), generator=generator, dtype=th.uint8),
        "physical": th.randn(6, 3, generator=generator),
    }
    per_member = {key: value.expand(3, *value.shape).clone() for key, value in shared.items()}  # (N, B, ...) batches
    actions = th.rand(6, 1, generator=generator) * 2 - 1
    with th.no_grad():
        ours = [model(shared, actions).normalized, model(per_member, actions.expand(3, -1, -1)).normalized]
        monkeypatch.setattr(ImageEnsembleModel, "_convolve", staticmethod(grouped_convolutions))
        reference = [model(shared, actions).normalized, model(per_member, actions.expand(3, -1, -1)).normalized]
    for mine, theirs in zip(ours, reference):
        assert th.allclose(mine, theirs, atol=1e-5, rtol=1e-5)
