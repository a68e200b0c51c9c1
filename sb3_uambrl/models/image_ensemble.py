"""The paper's image + physical environment model (Sec. III, Fig. 2, Appendix Table I).

A member encodes the 64x64 semantic image to a latent, embeds the 3 physical states and the action
(512 units each) into the ego's "physical code" that predicts the next physical state, and decodes
the image latent together with that code (the posterior of Fig. 2) into the next image; a reward head
(dense [512, 128, 1]) and an optional termination head read the same posterior.

The N members are held as one stack of parameters (``torch.func.stack_module_state``) and evaluated
in one pass with no Python loop over members: convolutions are grouped by member (members stacked on
the channel axis) in channels-last memory, dense layers are batched matmuls. Channels-last is
oneDNN's fast layout on CPUs (the transposed convolutions and the 1x1 output convolution are
1.5-10x faster in it, measured in ``benchmarks/ensemble_throughput.py``).

Choices where the paper is silent or inconsistent (also in the README):

- Decoder size: Table I's deconvolutions (kernels 4, 5, 6, 6; strides 1, 2, 2, 2) turn a 1x1 map into
  56x56, not 64x64. We project the posterior to a 64-channel 2x2 map instead, which the same layers
  turn into exactly 5, 13, 30, 64 pixels; a 1x1 convolution maps the last 8 channels to the image.
- Combining physical and action embeddings: elementwise product, the multiplicative action
  conditioning of the action-conditioned video prediction the paper builds on (its ref. [25]).
- Targets: the next image in [0, 1] (sigmoid output), the standardised change of the physical state,
  the standardised reward. ``residual_image=True`` (ours, off by default) adds the logit of the
  current image to the decoder's output, so an untrained member predicts "no change" instead of a
  gray frame: at 20 Hz the view moves by about one pixel per step, so the current frame is a far
  better first guess than the decoder's (untrained Urban-v0 models: squared error 9.8 data-std
  units without it, see ``benchmarks/uncertainty_calibration.py``).
- Uncertainty (eq. 16) on a normalised scale: the image group is divided by the real images' mean
  per-pixel std, physical and reward by their std; sigma^2 is the mean of the three groups' mean
  variances, so 4096 pixels do not drown the 3 physical states and the reward.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from torch import nn
from torch.func import stack_module_state

from sb3_uambrl.models.normalizer import Normalizer
from sb3_uambrl.models.vector_ensemble import EnsemblePrediction
from sb3_uambrl.models.uncertainty import ensemble_mean_variance

IMAGE_SIZE = 64
#: pixels are clamped to [eps, 1 - eps] before their logit (residual_image): 0 and 255 stay finite
RESIDUAL_EPS = 0.005


class ImageMember(nn.Module):
    """One member of the ensemble, layer for layer as in Appendix Table I.

    :param image_channels: channels of the input image (1 for the semantic view)
    :param physical_dim: number of physical states (3: yaw, lateral position, lateral velocity)
    :param action_dim: action dimension (1: steering)
    :param encoder_channels: Table I convolution channels [8, 16, 32, 64]
    :param encoder_kernels: Table I convolution kernels (5x5 each)
    :param encoder_strides: Table I convolution strides [2, 2, 2, 1]
    :param decoder_channels: Table I deconvolution channels [64, 32, 16, 8]
    :param decoder_kernels: Table I deconvolution kernels [4, 5, 6, 6]
    :param decoder_strides: Table I deconvolution strides [1, 2, 2, 2]
    :param embedding_dim: Table I physical and action embeddings (512)
    :param reward_hidden: Table I reward head hidden widths [512, 128] (then 1)
    :param learn_termination: add a termination logit head
    """

    def __init__(
        self,
        image_channels: int = 1,
        physical_dim: int = 3,
        action_dim: int = 1,
        encoder_channels: Sequence[int] = (8, 16, 32, 64),
        encoder_kernels: Sequence[int] = (5, 5, 5, 5),
        encoder_strides: Sequence[int] = (2, 2, 2, 1),
        decoder_channels: Sequence[int] = (64, 32, 16, 8),
        decoder_kernels: Sequence[int] = (4, 5, 6, 6),
        decoder_strides: Sequence[int] = (1, 2, 2, 2),
        embedding_dim: int = 512,
        reward_hidden: Sequence[int] = (512, 128),
        learn_termination: bool = True,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        channels = image_channels
        for out_channels, kernel, stride in zip(encoder_channels, encoder_kernels, encoder_strides):
            layers += [nn.Conv2d(channels, out_channels, kernel, stride), nn.ReLU()]
            channels = out_channels
        self.encoder = nn.Sequential(*layers, nn.Flatten())
        with th.no_grad():
            latent_dim = self.encoder(th.zeros(1, image_channels, IMAGE_SIZE, IMAGE_SIZE)).shape[1]
        self.physical_embedding = nn.Sequential(nn.Linear(physical_dim, embedding_dim), nn.ReLU())
        self.action_embedding = nn.Sequential(nn.Linear(action_dim, embedding_dim), nn.ReLU())
        self.next_physical = nn.Linear(embedding_dim, physical_dim)  # Table I: dense [3]
        posterior_dim = latent_dim + embedding_dim
        self.decoder_seed_channels = decoder_channels[0]
        self.decoder_input = nn.Linear(posterior_dim, decoder_channels[0] * 2 * 2)  # 2x2 map: 64x64 out
        layers = []
        channels = decoder_channels[0]
        for out_channels, kernel, stride in zip(decoder_channels, decoder_kernels, decoder_strides):
            layers += [nn.ConvTranspose2d(channels, out_channels, kernel, stride), nn.ReLU()]
            channels = out_channels
        self.decoder = nn.Sequential(*layers, nn.Conv2d(channels, image_channels, 1))
        widths = [posterior_dim, *reward_hidden]
        reward_layers: list[nn.Module] = []
        for width_in, width_out in zip(widths[:-1], widths[1:]):
            reward_layers += [nn.Linear(width_in, width_out), nn.ReLU()]
        self.reward_head = nn.Sequential(*reward_layers, nn.Linear(widths[-1], 1))
        self.termination_head = nn.Linear(posterior_dim, 1) if learn_termination else None

    def forward(self, image: th.Tensor, physical: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, ...]:
        """:param image: ``(B, C, 64, 64)`` in [0, 1]; ``physical``, ``action`` standardised / [-1, 1]
        :return: next-image logits ``(B, C, 64, 64)``, standardised physical change ``(B, 3)``,
            standardised reward ``(B,)``, termination logit ``(B,)`` (zeros without the head)"""
        latent = self.encoder(image)
        code = self.physical_embedding(physical) * self.action_embedding(action)  # ref. [25]: multiplicative
        posterior = th.cat([latent, code], dim=1)  # Fig. 2: physical code as posterior of the image
        seed = self.decoder_input(posterior).view(-1, self.decoder_seed_channels, 2, 2)
        image_logits = self.decoder(seed)
        reward = self.reward_head(posterior).squeeze(-1)
        terminal = self.termination_head(posterior).squeeze(-1) if self.termination_head is not None else reward * 0
        return image_logits, self.next_physical(code), reward, terminal


class ImageEnsembleModel(nn.Module):
    """N :class:`ImageMember` s evaluated in one grouped pass (eq. 5).

    :param observation_space: ``Dict(image=Box(0, 255, (C, 64, 64), uint8), physical=Box((P,)))`` or
        the image Box alone (then the physical branch gets zeros)
    :param action_space: ``Box`` action space ([-1, 1] policy actions)
    :param ensemble_size: N (the paper: 5)
    :param seed: member ``n`` is initialised under ``torch.manual_seed(seed + n)``
    :param learn_termination: add a termination head
    :param image_key: key of the image in a Dict observation
    :param physical_key: key of the physical state in a Dict observation
    :param residual_image: predict the next image's logits as the current image's logits plus the
        decoder output (ours; the paper's Table I decodes the frame outright)
    :param member_kwargs: further :class:`ImageMember` arguments (layer sizes)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        ensemble_size: int = 5,
        seed: int = 0,
        learn_termination: bool = True,
        image_key: str = "image",
        physical_key: str = "physical",
        residual_image: bool = False,
        **member_kwargs,
    ) -> None:
        super().__init__()
        self.residual_image = bool(residual_image)
        self.is_dict = isinstance(observation_space, spaces.Dict)
        if self.is_dict and not {image_key, physical_key} <= set(observation_space.spaces):
            raise ValueError(f"ImageEnsembleModel needs Dict keys {image_key!r} and {physical_key!r}, got {observation_space}")
        image_space = observation_space[image_key] if self.is_dict else observation_space
        if not isinstance(image_space, spaces.Box) or image_space.shape[1:] != (IMAGE_SIZE, IMAGE_SIZE):
            raise ValueError(f"ImageEnsembleModel needs channel-first {IMAGE_SIZE}x{IMAGE_SIZE} images, got {image_space}")
        self.image_key, self.physical_key = image_key, physical_key
        self.image_shape = image_space.shape
        self.physical_dim = int(np.prod(observation_space[physical_key].shape)) if self.is_dict else 0
        self.ensemble_size = ensemble_size
        self.learn_termination = learn_termination
        action_dim = int(np.prod(action_space.shape))
        members = []
        for member in range(ensemble_size):
            th.manual_seed(seed + member)  # Sec. III-B: each member from its own random seed
            members.append(
                ImageMember(self.image_shape[0], max(self.physical_dim, 1), action_dim, learn_termination=learn_termination, **member_kwargs)
            )
        self._template = [copy.deepcopy(members[0]).to("meta")]  # stateless skeleton, kept out of state_dict
        stacked, _ = stack_module_state(members)
        self.member_parameters = nn.ParameterDict({name.replace(".", ":"): nn.Parameter(value) for name, value in stacked.items()})
        self.physical_normalizer = Normalizer(max(self.physical_dim, 1))
        self.target_normalizer = Normalizer(max(self.physical_dim, 1) + 1)  # physical change, reward
        self.register_buffer("image_scale", th.ones(()))  # mean per-pixel std of real images, in [0, 1] units
        self.n_pixels = int(np.prod(self.image_shape))

    # ------------------------------------------------------------------ plumbing
    def _parameters_by_name(self) -> dict[str, th.Tensor]:
        return {name.replace(":", "."): value for name, value in self.member_parameters.items()}

    def member(self, index: int) -> ImageMember:
        """A standalone copy of member ``index`` (for inspection and tests)."""
        module = copy.deepcopy(self._template[0]).to_empty(device=next(iter(self.member_parameters.values())).device)
        with th.no_grad():
            for name, value in self._parameters_by_name().items():
                module.get_parameter(name).copy_(value[index])
        return module

    def _split_obs(self, obs) -> tuple[th.Tensor, th.Tensor]:
        image = obs[self.image_key] if self.is_dict else obs
        lead = image.shape[: image.dim() - 3]
        physical = obs[self.physical_key] if self.is_dict else th.zeros(*lead, 1, device=image.device)
        return image, physical.float().reshape(*lead, -1)

    def _run_members(self, image: th.Tensor, physical: th.Tensor, actions: th.Tensor, shared: bool) -> tuple[th.Tensor, ...]:
        """All members' :meth:`ImageMember.forward` in one pass: convolutions grouped by member
        (members stacked on the channel axis, channels-last memory), dense layers as ``baddbmm``."""
        params, size = self._parameters_by_name(), self.ensemble_size
        template = self._template[0]
        batch = image.shape[-4]
        if shared:  # one batch for all members: the first convolution reads the same channels for each
            physical, actions = physical.expand(size, -1, -1), actions.expand(size, -1, -1)
        else:  # (N, B, C, H, W) -> (B, N*C, H, W)
            image = image.transpose(0, 1).flatten(1, 2)
        maps = self._grouped(template.encoder, "encoder", image.contiguous(memory_format=th.channels_last), params, first_groups=1 if shared else size)
        latent = maps.reshape(batch, size, -1).transpose(0, 1)  # (N, B, latent), each member's Flatten order
        code = self._dense(template.physical_embedding, "physical_embedding", physical, params) * self._dense(
            template.action_embedding, "action_embedding", actions, params
        )  # ref. [25]: multiplicative
        posterior = th.cat([latent, code], dim=-1)  # Fig. 2: physical code as posterior of the image
        seed = self._dense(template.decoder_input, "decoder_input", posterior, params)
        seed = seed.view(size, batch, template.decoder_seed_channels * 4).transpose(0, 1).reshape(batch, -1, 2, 2)
        images = self._grouped(template.decoder, "decoder", seed.contiguous(memory_format=th.channels_last), params, first_groups=size)
        image_logits = images.reshape(batch, size, *self.image_shape).transpose(0, 1)
        reward = self._dense(template.reward_head, "reward_head", posterior, params).squeeze(-1)
        if template.termination_head is not None:
            terminal = self._dense(template.termination_head, "termination_head", posterior, params).squeeze(-1)
        else:
            terminal = reward * 0
        return image_logits, self._dense(template.next_physical, "next_physical", code, params), reward, terminal

    @staticmethod
    def _grouped(layers: nn.Sequential, prefix: str, x: th.Tensor, params: dict[str, th.Tensor], first_groups: int) -> th.Tensor:
        """Run a member's convolution stack for all N members at once (weights ``(N, ...)``)."""
        groups = first_groups
        for index, layer in enumerate(layers):
            if isinstance(layer, nn.ReLU):
                x = F.relu(x, inplace=True)
                continue
            if isinstance(layer, nn.Flatten):
                continue
            weight, bias = params[f"{prefix}.{index}.weight"], params[f"{prefix}.{index}.bias"]
            convolve = F.conv_transpose2d if isinstance(layer, nn.ConvTranspose2d) else F.conv2d
            x = convolve(x, weight.flatten(0, 1), bias.flatten(), stride=layer.stride, padding=layer.padding, groups=groups)
            groups = weight.shape[0]  # after the first layer every member reads its own channels
        return x

    @staticmethod
    def _dense(layers: nn.Module, prefix: str, x: th.Tensor, params: dict[str, th.Tensor]) -> th.Tensor:
        """A member's dense layer(s) for all members: ``(N, B, in) -> (N, B, out)``."""
        modules = layers if isinstance(layers, nn.Sequential) else [layers]
        for index, layer in enumerate(modules):
            if isinstance(layer, nn.ReLU):
                x = F.relu(x)
                continue
            name = f"{prefix}.{index}" if isinstance(layers, nn.Sequential) else prefix
            x = th.baddbmm(params[f"{name}.bias"].unsqueeze(1), x, params[f"{name}.weight"].transpose(1, 2))
        return x

    def _raw_outputs(self, obs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        image, physical = self._split_obs(obs)
        shared = image.dim() == 4  # (B, C, H, W): the same batch for every member
        image = image.float() / 255.0
        physical = self.physical_normalizer.normalize(physical)
        image_logits, *rest = self._run_members(image, physical, actions.float(), shared)
        if self.residual_image:  # the decoder predicts the change of the frame, in logit space
            image_logits = image_logits + th.logit(image.clamp(RESIDUAL_EPS, 1.0 - RESIDUAL_EPS))
        return (image_logits, *rest)

    def _normalized(self, image_logits: th.Tensor, physical: th.Tensor, reward: th.Tensor) -> th.Tensor:
        """Concatenate [image / image_scale, physical, reward] into the (..., D) standardised vector."""
        image = th.sigmoid(image_logits).flatten(-3) / self.image_scale
        return th.cat([image, physical, reward.unsqueeze(-1)], dim=-1)

    # ------------------------------------------------------------------ the ensemble-model interface
    @th.no_grad()
    def fit_normalizers(self, obs, actions: th.Tensor, next_obs, rewards: th.Tensor) -> None:
        """Statistics of the real data: physical states, their changes, rewards, pixel spread."""
        _, physical = self._split_obs(obs)
        next_image, next_physical = self._split_obs(next_obs)
        self.physical_normalizer.fit(physical)
        self.target_normalizer.fit(th.cat([next_physical - physical, rewards.float().reshape(-1, 1)], dim=1))
        sample = next_image[th.randperm(len(next_image), device=next_image.device)[:4096]].float() / 255.0
        self.image_scale.copy_(sample.std(dim=0, unbiased=False).mean().clamp_min(1e-3))

    def forward(self, obs, actions: th.Tensor) -> EnsemblePrediction:
        image_logits, physical, reward, terminal = self._raw_outputs(obs, actions)
        return EnsemblePrediction(self._normalized(image_logits, physical, reward), terminal if self.learn_termination else None)

    def _group_mean(self, per_output: th.Tensor) -> th.Tensor:
        """Mean over the image, physical and reward groups of each group's mean (``(..., D) -> (...)``)."""
        groups = [per_output[..., : self.n_pixels], per_output[..., self.n_pixels : -1], per_output[..., -1:]]
        if self.physical_dim == 0:
            groups.pop(1)
        return th.stack([group.mean(dim=-1) for group in groups]).mean(dim=0)

    def uncertainty(self, prediction: EnsemblePrediction, member_variance: float = 0.0) -> th.Tensor:
        """sigma^2 of eq. (16) per row: mean over the image, physical and reward groups of each
        group's mean standardised variance (see the module docstring)."""
        return self._group_mean(ensemble_mean_variance(prediction.normalized, member_variance)[1])

    def prediction_error(self, prediction: EnsemblePrediction, obs, next_obs, rewards: th.Tensor) -> th.Tensor:
        """Squared error of the ensemble mean (eq. 15) per row, in the units of :meth:`uncertainty` (``(B,)``)."""
        _, physical = self._split_obs(obs)
        next_image, next_physical = self._split_obs(next_obs)
        change = self.target_normalizer.normalize(th.cat([next_physical - physical, rewards.float().reshape(-1, 1)], dim=-1))
        image = (next_image.float() / 255.0).flatten(1) / self.image_scale
        n_change = prediction.normalized.shape[-1] - self.n_pixels  # image-only: the reward alone
        target = th.cat([image, change[..., change.shape[-1] - n_change :]], dim=-1)
        return self._group_mean((prediction.normalized.mean(dim=0) - target) ** 2)

    def decode(self, obs, normalized: th.Tensor) -> tuple[dict[str, th.Tensor] | th.Tensor, th.Tensor]:
        """One standardised prediction per row -> next observation (uint8-valued image) and reward."""
        image = (normalized[:, : self.n_pixels] * self.image_scale).clamp(0.0, 1.0)
        image = th.round(image * 255.0).reshape(len(normalized), *self.image_shape)
        change = self.target_normalizer.denormalize(normalized[:, self.n_pixels :])
        reward = change[:, -1]
        if not self.is_dict:
            return image, reward
        _, physical = self._split_obs(obs)
        return {self.image_key: image, self.physical_key: physical + change[:, :-1]}, reward

    def loss(self, obs, actions: th.Tensor, next_obs, rewards: th.Tensor, terminals: th.Tensor) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Eq. (4) per member on ``(N, B, ...)`` batches: image, physical and reward MSE (+ BCE)."""
        image_logits, physical_change, reward, terminal = self._raw_outputs(obs, actions)
        _, physical = self._split_obs(obs)
        next_image, next_physical = self._split_obs(next_obs)
        target = self.target_normalizer.normalize(th.cat([next_physical - physical, rewards.float().unsqueeze(-1)], dim=-1))
        parts = {
            "image_mse": ((th.sigmoid(image_logits) - next_image.float() / 255.0) ** 2).mean(dim=(1, 2, 3, 4)),
            "reward_mse": ((reward - target[..., -1]) ** 2).mean(dim=1),
        }
        total = parts["image_mse"] / self.image_scale**2 + parts["reward_mse"]
        if self.is_dict:
            parts["state_mse"] = ((physical_change - target[..., :-1]) ** 2).mean(dim=(1, 2))
            total = total + parts["state_mse"]
        if self.learn_termination:
            parts["terminal_bce"] = F.binary_cross_entropy_with_logits(terminal, terminals.float(), reduction="none").mean(dim=1)
            total = total + parts["terminal_bce"]
        return total, parts
