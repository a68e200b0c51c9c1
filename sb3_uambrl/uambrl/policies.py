"""The paper's actor and critic networks (Appendix Tables II-III) as an SB3 SAC policy.

- Actor (Table III): conv [8, 16, 32] (6x6, stride 2) -> dense 256 -> dense 64 -> SAC's squashed
  Gaussian over the action.
- Critic (Table II): the same conv stack -> dense 256, concatenated with a 64-unit action embedding
  -> 64 -> 64 -> 1; twin critics and their targets as in SAC.

Works on an image ``Box`` (any size SB3 accepts) or on a ``Dict`` with an ``"image"`` key; the other keys
(the physical state) are for the environment model and feed the policy only with ``use_physical=True``.
Other Dicts take SB3's ``"MultiInputPolicy"``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim, is_image_space
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn


class PaperCnnExtractor(BaseFeaturesExtractor):
    """Tables II-III feature extractor: conv [8, 16, 32] (kernel 6x6, stride 2, ReLU) -> dense 256.

    :param observation_space: an image Box ``(C, H, W)`` or a Dict holding one under ``image_key``
    :param features_dim: width of the dense layer after the convolutions (256)
    :param channels: convolution channels ([8, 16, 32])
    :param kernel_size: convolution kernel (6)
    :param stride: convolution stride (2)
    :param image_key: key of the image in a Dict observation
    :param use_physical: also concatenate the other (vector) keys of a Dict observation before the
        dense layer, the driving env's ``road_users`` boxes among them where it observes them (the paper's policy
        sees the image only: default False)
    :param normalized_image: the image is already float in [0, 1] (SB3's ``normalize_images=False``
        case, as ``NatureCNN``); otherwise a uint8 image in [0, 255] is required
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        features_dim: int = 256,
        channels: Sequence[int] = (8, 16, 32),
        kernel_size: int = 6,
        stride: int = 2,
        image_key: str = "image",
        use_physical: bool = False,
        normalized_image: bool = False,
    ) -> None:
        super().__init__(observation_space, features_dim)
        is_dict = isinstance(observation_space, spaces.Dict)
        dict_space = cast(spaces.Dict, observation_space)  # its keys are read only where is_dict
        if is_dict and image_key not in dict_space.spaces:
            raise ValueError(
                f"the paper's CnnPolicy reads the {image_key!r} key of a Dict observation, and this Dict has keys "
                f'{list(dict_space.spaces)}: use "MultiInputPolicy" (SB3\'s CombinedExtractor) for other Dicts, '
                f"or pass policy_kwargs=dict(features_extractor_kwargs=dict(image_key=...))"
            )
        image_space = dict_space[image_key] if is_dict else observation_space
        if not is_image_space(image_space, check_channels=False, normalized_image=normalized_image):  # as SB3's NatureCNN
            raise ValueError(
                f"the paper's CnnPolicy needs an image (a uint8 Box (C, H, W) in [0, 255]), got {image_space}: "
                'use "MlpPolicy" for vectors and "MultiInputPolicy" for Dicts'
            )
        self.image_key = image_key if is_dict else None
        self.extra_keys = [key for key in dict_space.spaces if key != image_key] if (is_dict and use_physical) else []
        layers: list[nn.Module] = []
        assert image_space.shape is not None  # an image Box (is_image_space)
        in_channels = image_space.shape[0]
        for out_channels in channels:
            layers += [nn.Conv2d(in_channels, out_channels, kernel_size, stride), nn.ReLU()]
            in_channels = out_channels
        self.cnn = nn.Sequential(*layers, nn.Flatten())
        with th.no_grad():
            n_flat = self.cnn(th.zeros(1, *image_space.shape)).shape[1]
        n_extra = sum(int(th.tensor(dict_space[key].shape).prod()) for key in self.extra_keys)
        self.linear = nn.Sequential(nn.Linear(n_flat + n_extra, features_dim), nn.ReLU())

    def forward(self, observations: PyTorchObs) -> th.Tensor:
        by_key = cast("dict[str, th.Tensor]", observations)  # a Dict observation wherever image_key or extra_keys is set
        image = by_key[self.image_key] if self.image_key is not None else observations
        features = self.cnn(image)
        if self.extra_keys:
            features = th.cat([features, *(by_key[key].flatten(1) for key in self.extra_keys)], dim=1)
        return self.linear(features)


class ActionEmbeddingQNetwork(nn.Module):
    """One Table II Q-head: [features, embed(action)] -> net_arch -> 1.

    :param features_dim: width of the state features (256)
    :param action_dim: action dimension
    :param action_embedding_dim: width of the action embedding (64)
    :param net_arch: hidden widths after the concatenation ([64, 64])
    :param activation_fn: activation function
    """

    def __init__(
        self, features_dim: int, action_dim: int, action_embedding_dim: int, net_arch: list[int], activation_fn: type[nn.Module]
    ) -> None:
        super().__init__()
        self.action_embedding = nn.Sequential(nn.Linear(action_dim, action_embedding_dim), activation_fn())
        self.head = nn.Sequential(*create_mlp(features_dim + action_embedding_dim, 1, net_arch, activation_fn))

    def forward(self, features: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.head(th.cat([features, self.action_embedding(actions)], dim=1))


class ActionEmbeddingCritic(BaseModel):
    """Twin Q-networks of Table II on shared state features (drop-in for SB3's ``ContinuousCritic``).

    :param observation_space: observation space
    :param action_space: action space
    :param net_arch: hidden widths after the action concatenation ([64, 64])
    :param features_extractor: the critic's :class:`PaperCnnExtractor`
    :param features_dim: its output width
    :param activation_fn: activation function
    :param normalize_images: divide images by 255
    :param n_critics: number of Q-networks (2: clipped double Q)
    :param share_features_extractor: the extractor is the actor's (then not trained by the critic loss)
    :param action_embedding_dim: width of the action embedding (Table II: 64)
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        action_embedding_dim: int = 64,
    ) -> None:
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        action_dim = get_action_dim(action_space)
        self.q_networks: list[ActionEmbeddingQNetwork] = []
        for index in range(n_critics):
            q_network = ActionEmbeddingQNetwork(features_dim, action_dim, action_embedding_dim, net_arch, activation_fn)
            self.add_module(f"qf{index}", q_network)
            self.q_networks.append(q_network)

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return tuple(q_network(features, actions) for q_network in self.q_networks)

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        with th.no_grad():
            features = self.extract_features(obs, self.features_extractor)
        return self.q_networks[0](features, actions)


class PaperCnnPolicy(SACPolicy):
    """SAC policy with the paper's actor (Table III) and critic (Table II).

    Arguments are those of :class:`~stable_baselines3.sac.policies.SACPolicy` with the paper's defaults,
    plus ``action_embedding_dim``.

    :param observation_space: image Box or Dict with an ``"image"`` key
    :param action_space: action space
    :param lr_schedule: learning rate schedule
    :param net_arch: hidden widths after the 256-unit features: ``pi`` (Table III: [64]) and ``qf``
        (after the action embedding, Table II: [64, 64])
    :param activation_fn: activation function (ReLU)
    :param use_sde: use gSDE
    :param log_std_init: initial log std
    :param use_expln: use expln instead of exp for gSDE
    :param clip_mean: clip the Gaussian mean
    :param features_extractor_class: feature extractor (:class:`PaperCnnExtractor`)
    :param features_extractor_kwargs: its keyword arguments (e.g. ``use_physical=True``)
    :param normalize_images: divide images by 255
    :param optimizer_class: optimizer (Adam, as in the paper)
    :param optimizer_kwargs: optimizer keyword arguments
    :param n_critics: number of critics (2)
    :param share_features_extractor: share the CNN between actor and critic (the paper: separate)
    :param action_embedding_dim: critic's action embedding width (Table II: 64)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = PaperCnnExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        action_embedding_dim: int = 64,
    ) -> None:
        self.action_embedding_dim = action_embedding_dim  # read by make_critic() during super().__init__
        if not normalize_images and issubclass(features_extractor_class, PaperCnnExtractor):  # as SB3 does for NatureCNN
            features_extractor_kwargs = {**(features_extractor_kwargs or {}), "normalized_image": True}
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch if net_arch is not None else {"pi": [64], "qf": [64, 64]},
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        # SACPolicy records neither: without them a standalone load() would build another network
        data.update(action_embedding_dim=self.action_embedding_dim, share_features_extractor=self.share_features_extractor)
        return data

    def make_critic(  # type: ignore[override]  # SB3 annotates ContinuousCritic; ours is a drop-in, not a subclass
        self, features_extractor: BaseFeaturesExtractor | None = None
    ) -> ActionEmbeddingCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return ActionEmbeddingCritic(**critic_kwargs, action_embedding_dim=self.action_embedding_dim).to(self.device)
