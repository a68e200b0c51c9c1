"""Synthetic image transitions for the image-model tests (a bright area whose edge moves with the action)."""

import numpy as np
import torch as th

from sb3_uambrl.models import TransitionData


def draw_edge(columns):
    """Images bright left of a vertical edge at each column."""
    images = np.zeros((len(columns), 1, 64, 64), dtype=np.float32)
    for i, c in enumerate(columns):
        images[i, 0, :, :c] = 255.0
    return images


def moving_block_data(n=64, seed=0):
    """A bright area whose edge moves sideways with the action; physical = the edge's column."""
    rng = np.random.default_rng(seed)
    position = rng.integers(8, 57, size=n)
    action = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
    next_position = np.clip(position + np.round(6 * action[:, 0]).astype(int), 4, 60)
    draw = draw_edge

    obs = {
        "image": th.as_tensor(draw(position)),
        "physical": th.as_tensor(np.stack([position, position, 0 * position], 1), dtype=th.float32),
    }
    next_obs = {
        "image": th.as_tensor(draw(next_position)),
        "physical": th.as_tensor(np.stack([next_position, next_position, 0 * position], 1), dtype=th.float32),
    }
    reward = th.as_tensor(-np.abs(next_position - 32) / 32.0, dtype=th.float32)
    return TransitionData(obs, th.as_tensor(action), next_obs, reward, th.zeros(n))
