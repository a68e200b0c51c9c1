"""The NGU embedding network of Table II ("DETAILS OF THE NGU REWARD SCHEME").

Both the fixed network f(.|phi) and the adjustable network f(.) of eq. (26) have this
architecture: input 64x64x1, convolutions with [8, 16] features (kernel 5x5, stride 2), then a
dense layer of 128 features. Table II lists no activation; ReLU follows each convolution (as in
RND/NGU) and the dense output is linear.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


class NGUEmbeddingNet(nn.Module):
    """Conv [8, 16] (5x5, stride 2) -> dense 128 embedding of a channel-first image (Table II).

    :param n_input_channels: channels of the image (Table II: 1, the semantic grey image).
    :param height: image height in pixels (Table II: 64).
    :param width: image width in pixels (Table II: 64).
    :param features_dim: output features of the dense layer (Table II: 128).
    :param conv_channels: output features of each convolution (Table II: [8, 16]).
    :param kernel_size: convolution kernel size (Table II: 5).
    :param stride: convolution stride (Table II: 2).
    """

    def __init__(
        self,
        n_input_channels: int = 1,
        height: int = 64,
        width: int = 64,
        features_dim: int = 128,
        conv_channels: Sequence[int] = (8, 16),
        kernel_size: int = 5,
        stride: int = 2,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_channels = int(n_input_channels)
        for out_channels in conv_channels:
            layers += [nn.Conv2d(in_channels, int(out_channels), kernel_size, stride=stride), nn.ReLU()]
            in_channels = int(out_channels)
        layers.append(nn.Flatten())
        self.cnn = nn.Sequential(*layers)
        with torch.no_grad():  # 64x64 -> 30x30 -> 13x13, so 16 * 13 * 13 = 2704 inputs to the dense layer
            n_flatten = int(self.cnn(torch.zeros(1, int(n_input_channels), int(height), int(width))).shape[1])
        self.linear = nn.Linear(n_flatten, int(features_dim))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """:param images: float images (batch, channels, height, width), scaled to [0, 1].
        :return: embeddings (batch, features_dim)."""
        return self.linear(self.cnn(images))
