"""An ensemble of MLPs evaluated as one batched module (Sec. III-B, eq. 5).

Each layer holds the weights of all N members in one tensor of shape ``(N, in, out)``;
a forward pass is one batched matmul per layer, never a Python loop over members.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import torch as th
from torch import nn


class BatchedLinear(nn.Module):
    """``N`` independent linear layers applied in one ``torch.baddbmm``.

    :param ensemble_size: number of members N
    :param in_features: input width
    :param out_features: output width
    :param seeds: one seed per member; member ``n`` is initialised exactly like
        ``nn.Linear(in_features, out_features)`` under ``torch.manual_seed(seeds[n])``
    """

    def __init__(self, ensemble_size: int, in_features: int, out_features: int, seeds: Sequence[int]) -> None:
        super().__init__()
        if len(seeds) != ensemble_size:
            raise ValueError(f"need one seed per member, got {len(seeds)} for {ensemble_size} members")
        self.in_features = in_features
        self.out_features = out_features
        weights, biases = [], []
        for seed in seeds:
            generator = th.Generator().manual_seed(int(seed))
            bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default (Kaiming-uniform with a=sqrt(5))
            weights.append(th.empty(in_features, out_features).uniform_(-bound, bound, generator=generator))
            biases.append(th.empty(1, out_features).uniform_(-bound, bound, generator=generator))
        self.weight = nn.Parameter(th.stack(weights))
        self.bias = nn.Parameter(th.stack(biases))

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: ``(N, B, in)`` -> ``(N, B, out)``"""
        return th.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return f"ensemble_size={self.weight.shape[0]}, in_features={self.in_features}, out_features={self.out_features}"


#: rows per chunk of a gradient-free forward on the CPU: a chunk's activations (a few MB) stay in cache, where a whole
#: batch of rollouts (``(N, 100000, 200)`` per layer) is allocated afresh, page by page, at every layer. The outputs
#: agree with one pass to float rounding: MKL may pick another kernel for a chunk's row count (one pass is no more
#: bit-stable than that: its last bits follow the thread count too)
ROWS_PER_CHUNK = 1024


class BatchedMLP(nn.Module):
    """N MLPs ``in -> hidden... -> out`` with SiLU activations, evaluated in one batched call.

    :param ensemble_size: number of members N (eq. 5)
    :param in_features: input width
    :param out_features: output width
    :param hidden_sizes: widths of the hidden layers
    :param seed: member ``n`` layer ``l`` is initialised from seed ``seed + 1000 * n + l``
        so that every member starts from its own random initialisation (Sec. III-B)
    """

    def __init__(
        self,
        ensemble_size: int,
        in_features: int,
        out_features: int,
        hidden_sizes: Sequence[int] = (200, 200, 200),
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.ensemble_size = ensemble_size
        widths = [in_features, *hidden_sizes, out_features]
        self.layers = nn.ModuleList(
            BatchedLinear(
                ensemble_size,
                widths[layer],
                widths[layer + 1],
                seeds=[seed + 1000 * member + layer for member in range(ensemble_size)],
            )
            for layer in range(len(widths) - 1)
        )
        self.activation = nn.SiLU()

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: ``(N, B, in)``, or ``(B, in)`` to feed the same batch to every member -> ``(N, B, out)``"""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.ensemble_size, -1, -1)
        rows = x.shape[1]
        if rows > ROWS_PER_CHUNK and x.device.type == "cpu" and not th.is_grad_enabled():  # rollouts, holdout errors
            return th.cat([self._layers(x[:, i : i + ROWS_PER_CHUNK]) for i in range(0, rows, ROWS_PER_CHUNK)], dim=1)
        return self._layers(x)

    def _layers(self, x: th.Tensor) -> th.Tensor:
        for layer in self.layers[:-1]:
            x = self.activation(layer(x))
        return self.layers[-1](x)

    def member(self, index: int) -> nn.Sequential:
        """A standalone ``nn.Sequential`` copy of one member (for inspection and tests)."""
        modules: list[nn.Module] = []
        for layer in cast("Sequence[BatchedLinear]", self.layers):
            linear = nn.Linear(layer.in_features, layer.out_features)
            with th.no_grad():
                linear.weight.copy_(layer.weight[index].T)
                linear.bias.copy_(layer.bias[index, 0])
            modules += [linear, nn.SiLU()]
        return nn.Sequential(*modules[:-1])
