"""The ensembles' view of vector and discrete observations: one flat float vector per state.

SB3's policies one-hot encode ``Discrete`` and ``MultiDiscrete`` observations and read ``MultiBinary``
bits as floats (``preprocess_obs``); the models read them the same way, so eq. (1)'s next state of a
discrete key is a score per category. :meth:`ObservationCodec.decode` turns the scores back into the
space's values: the best-scoring category of each one-hot block, a bit where its score passes 0.5
(its two categories' argmax). Boxes are flattened as they are. A non-finite score stays non-finite, so a
diverged prediction is dropped by the rollout like any NaN and never enters D_M as a valid category.
"""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces

#: the observation spaces the codec reads (a ``Dict`` of them too)
VECTOR_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


class Part(NamedTuple):
    """One key of the observation: where it sits in the flat vector and how it is encoded."""

    key: str | None
    space: spaces.Space
    shape: tuple[int, ...]  # as SB3's buffers store it (Discrete: (1,))
    width: int  # columns in the flat vector


def stored_shape(space: spaces.Space) -> tuple[int, ...]:
    """The shape SB3's buffers give a value of ``space`` (``get_obs_shape``: a Discrete is ``(1,)``)."""
    return (1,) if isinstance(space, spaces.Discrete) else tuple(int(d) for d in cast("tuple[int, ...]", space.shape))


def encoded_width(space: spaces.Space) -> int:
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    if isinstance(space, spaces.MultiDiscrete):
        return int(np.sum(space.nvec))
    return int(np.prod(cast("tuple[int, ...]", space.shape)))


class ObservationCodec:
    """Encode observations of ``space`` (or of ``keys`` of a Dict) as flat floats and decode them back.

    :param space: a Box, Discrete, MultiDiscrete or MultiBinary space, or a Dict of them
    :param keys: the Dict keys to read, in order (default all); ignored for a non-Dict space
    """

    def __init__(self, space: spaces.Space, keys: list[str] | None = None) -> None:
        self.is_dict = isinstance(space, spaces.Dict)
        dict_space = cast(spaces.Dict, space)  # read only where is_dict
        subspaces = (
            {key: dict_space[key] for key in (keys if keys is not None else list(dict_space.spaces))}
            if self.is_dict
            else {None: space}
        )
        for key, subspace in subspaces.items():
            if not isinstance(subspace, VECTOR_SPACES):
                where = f"Dict key {key!r}" if key is not None else "the observation space"
                raise ValueError(f"{where} must be a Box, Discrete, MultiDiscrete or MultiBinary space, got {subspace}")
            if isinstance(subspace, spaces.MultiDiscrete) and subspace.nvec.ndim != 1:
                raise ValueError(
                    f"a MultiDiscrete observation must be 1-D (as SB3's policies read it), got nvec {subspace.nvec.shape}"
                )
        self.parts = [Part(key, subspace, stored_shape(subspace), encoded_width(subspace)) for key, subspace in subspaces.items()]
        self.widths = [part.width for part in self.parts]
        self.dim = sum(self.widths)

    @property
    def keys(self) -> list[str | None]:
        return [part.key for part in self.parts]

    def _value(self, obs: Any, key: str | None) -> th.Tensor:
        return obs if key is None else obs[key]

    def encode(self, obs: Any) -> th.Tensor:
        """``(..., dim)`` floats of an observation (a tensor, or a dict holding the codec's keys) of leading shape ``...``."""
        columns = []
        for part in self.parts:
            value = self._value(obs, part.key)
            lead = value.shape[: value.dim() - len(part.shape)]
            space = part.space
            if isinstance(space, spaces.Discrete):
                columns.append(F.one_hot((value.reshape(*lead).long() - int(space.start)), int(space.n)).float())
            elif isinstance(space, spaces.MultiDiscrete):
                codes = value.long() - th.as_tensor(space.start, device=value.device)
                columns += [F.one_hot(codes[..., i], int(n)).float() for i, n in enumerate(space.nvec)]
            else:
                columns.append(value.float().reshape(*lead, part.width))
        return th.cat(columns, dim=-1)

    def decode(self, flat: th.Tensor) -> Any:
        """The observation (a tensor, or a dict of the codec's keys) of ``(..., dim)`` scores, each value shaped
        as SB3's buffers store it; discrete values as floats holding the category (NaN where a score is not finite)."""
        lead = flat.shape[:-1]
        out = {}
        for part, block in zip(self.parts, flat.split(self.widths, dim=-1)):
            space = part.space
            if isinstance(space, spaces.Discrete):
                value = _categories(block, int(space.start)).reshape(*lead, 1)
            elif isinstance(space, spaces.MultiDiscrete):
                starts = np.asarray(space.start).reshape(-1)
                blocks = block.split([int(n) for n in space.nvec], dim=-1)
                value = th.stack([_categories(b, int(s)) for b, s in zip(blocks, starts)], dim=-1)
            elif isinstance(space, spaces.MultiBinary):
                bits = (block > 0.5).float()
                value = th.where(th.isfinite(block), bits, th.nan).reshape(*lead, *part.shape)
            else:
                value = block.reshape(*lead, *part.shape)
            out[part.key] = value
        return out if self.is_dict else out[None]


def _categories(scores: th.Tensor, start: int) -> th.Tensor:
    """The best-scoring category of each row ``(...)`` as floats, NaN where a score is not finite."""
    best = (scores.argmax(dim=-1) + start).float()
    return th.where(th.isfinite(scores).all(dim=-1), best, th.nan)
