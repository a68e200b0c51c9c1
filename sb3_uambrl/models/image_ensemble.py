"""The paper's image + physical environment model (Sec. III, Fig. 2, Appendix Table I).

A member encodes the 64x64 semantic image to a latent, embeds the 3 physical states and the action
(512 units each) into the ego's "physical code" that predicts the next physical state, and decodes
the image latent together with that code (the posterior of Fig. 2) into the next image; a reward head
(dense [512, 128, 1]) and an optional termination head read the same posterior.

The N members are held as one stack of parameters (``torch.func.stack_module_state``) and evaluated
in one pass: dense layers are batched matmuls, convolutions run member by member (faster on CPU than
one grouped convolution) in channels-last memory. Channels-last is
oneDNN's fast layout on CPUs (docs/research/ensemble_throughput.md, ``benchmarks/ensemble_throughput.py``).

Choices where the paper is silent or inconsistent (also in docs/paper_choices.md):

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
- Terminal-aware reward (ours; the paper has one reward head and no termination): eq. (27)'s
  reward is heavy-tailed, a crash costs about -19 where a continuing step earns about 1 (std 0.11
  over continuing steps, 1.06 over all), and one regression head fitted to both predicts crashes at
  -5..+1 (``benchmarks/uncertainty_calibration.py``), so virtual crashes teach SAC that crashing is
  cheap. With a termination head, Table I's reward head regresses the reward of *continuing*
  transitions only (standardised by their own statistics) and the termination head has a second
  output, the reward of a *terminal* transition, fitted on the terminal rows only (centred on their
  mean, in units of the std of all rewards). A virtual step that the termination decision ends takes
  the terminal reward (:attr:`EnsemblePrediction.terminal_rewards`); sigma^2 and the error cover the
  continuation reward, as rollouts only continue through continuing steps.
- Uncertainty (eq. 16) on a normalised scale: pixels are divided by the root of the real images' mean
  per-pixel variance, physical and reward by their std, so in every group a prediction of the data's
  mean has a squared error of 1; sigma^2 is the mean of the three groups' mean variances, so 4096
  pixels do not drown the 3 physical states and the reward. (Dividing pixels by their mean per-pixel
  std instead put that point at E[var] / E[std]^2, 2.9 on Urban-v0's sparse semantic frames, where
  copying the current frame already scores 1.8: calibrated sigma^2 then read a model better than
  copying as useless and gave k* = 0.) The training loss (eq. 4) keeps the pixel MSE in units of
  the mean per-pixel std: weighting it in the variance unit halved what the image decoder learned
  (Urban-v0, 4 refits: error 0.51-0.75 against 0.27-0.37, copying the frame: 0.61).

Other observation spaces (ours; the paper has only its 64x64 view and 3 physical states):

- Any channel-first uint8 image ``(C, H, W)`` (SB3 transposes channel-last ones first). The paper's
  64x64 case is Table I exactly. Elsewhere the same layers are kept and sized to the input: the
  encoder keeps Table I's unpadded convolutions when they leave at least a 1x1 map (inputs of about
  61 px and more), else pads each by half its kernel; the decoder starts from the smallest map that
  Table I's deconvolutions grow to at least H x W (``8 h0 + 48`` pixels: 2x2 -> 64, 5x5 -> 88 for 84,
  6x6 -> 96) and the centre H x W of its output is the prediction.
- Frame stacks (``frame_stack = n``, which UAMBRLSAC reads from a ``VecFrameStack``): a member
  predicts only the newest ``C / n`` channels and the next observation is the stack shifted by one
  frame, so the model never predicts frames it already has (``residual_image`` then starts from
  the newest frame). ``VecFrameStack`` stacks a Dict's vector keys too: their next value is the
  shifted stack with the predicted newest entries.
- Dict observations with any keys: every image key gets its own encoder and decoder (their
  latents are concatenated into the posterior), all other Box keys are flattened into one physical
  vector for the physical branch and split back per key; the paper's ``{image, physical}`` is the
  special case. A Box image alone gives the physical branch a constant zero input.

No decoder (``image_head=False``, ours): members keep the encoders, the physical branch and the heads
of Table I but no deconvolutions, so they predict the physical state and the reward only; the image
still feeds the reward and termination heads through the posterior. It is for rollouts whose virtual
frames do not come from the decoder (UAMBRLSAC's ``virtual_image="ego_motion"``): there the decoder
is most of a refit's cost (docs/research/ensemble_throughput.md) and nothing reads its frame. :meth:`ImageEnsembleModel.decode` then holds the frames.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from torch import nn
from torch.func import stack_module_state

from sb3_uambrl.models.normalizer import Normalizer
from sb3_uambrl.models.observation_codec import ObservationCodec
from sb3_uambrl.models.uncertainty import bounded_log_variance, checked_variance_rows, ensemble_mean_variance, variance_nll
from sb3_uambrl.models.vector_ensemble import EnsemblePrediction

#: the paper's image size (Table I)
IMAGE_SIZE = 64
#: pixels are clamped to [eps, 1 - eps] before their logit (residual_image): 0 and 255 stay finite
RESIDUAL_EPS = 0.005
ImageShape = tuple[int, int, int]
#: the output groups of sigma^2 and the error, in the order of the standardised vector
ALL_GROUPS = ("image", "physical", "reward")


def grouped_convolutions(
    layers: nn.Sequential, prefix: str, x: th.Tensor, params: dict[str, th.Tensor], first_groups: int
) -> th.Tensor:
    """:meth:`ImageEnsembleModel._convolve` as one grouped convolution per layer (members stacked on the channel
    axis, ``groups=N``): the 0.1 implementation, kept as the reference the member-by-member one is checked and
    timed against (``tests/test_member_convolutions.py``, ``benchmarks/refit_cost.py``)."""
    groups = first_groups
    for index, layer in enumerate(layers):
        if isinstance(layer, nn.ReLU):
            x = F.relu(x)
        elif not isinstance(layer, nn.Flatten):
            weight, bias = params[f"{prefix}.{index}.weight"], params[f"{prefix}.{index}.bias"]
            convolve: Callable[..., th.Tensor] = F.conv_transpose2d if isinstance(layer, nn.ConvTranspose2d) else F.conv2d
            x = convolve(
                x.contiguous(memory_format=th.channels_last),
                weight.flatten(0, 1),
                bias.flatten(),
                stride=layer.stride,
                padding=layer.padding,
                groups=groups,
            )
            groups = weight.shape[0]
    return x


def _encoder_padding(height: int, width: int, kernels: Sequence[int], strides: Sequence[int]) -> list[int]:
    """Table I's unpadded convolutions where they leave a map of at least 1x1, else half-kernel padding."""
    for padding in ([0] * len(kernels), [k // 2 for k in kernels]):
        h, w = height, width
        for kernel, stride, pad in zip(kernels, strides, padding):
            h, w = (h + 2 * pad - kernel) // stride + 1, (w + 2 * pad - kernel) // stride + 1
            if h < 1 or w < 1:
                break
        else:
            return padding
    raise ValueError(f"a {height}x{width} image is too small for the encoder's kernels {list(kernels)}")


def _decoder_seed(size: int, kernels: Sequence[int], strides: Sequence[int]) -> tuple[int, int]:
    """The smallest first map (and its output size) that the deconvolutions grow to at least ``size``."""
    seed = 1
    while True:
        out = seed
        for kernel, stride in zip(kernels, strides):
            out = (out - 1) * stride + kernel  # ConvTranspose2d, no padding
        if out >= size:
            return seed, out
        seed += 1


class ImageMember(nn.Module):
    """One member of the ensemble, layer for layer as in Appendix Table I.

    :param image_shapes: ``(C, H, W)`` of each image input (Table I: one ``(1, 64, 64)``)
    :param predicted_channels: channels predicted per image (C, or C / n for an n-frame stack)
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
    :param learn_termination: add a termination head: the logit of "next state is terminal" and the
        standardised reward of a terminal transition (module docstring)
    :param learn_variance: add a variance head (ours): the raw log-variance of the image, physical and
        reward groups, read from the *detached* posterior (see :class:`ImageEnsembleModel`)
    :param variance_hidden: hidden width of the variance head
    :param decode_images: build the decoders (Table I); ``False`` (ours): no deconvolutions, the member
        predicts the physical state and the reward only
    """

    def __init__(
        self,
        image_shapes: Sequence[ImageShape] = ((1, IMAGE_SIZE, IMAGE_SIZE),),
        predicted_channels: Sequence[int] | None = None,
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
        learn_variance: bool = False,
        variance_hidden: int = 128,
        decode_images: bool = True,
    ) -> None:
        super().__init__()
        self.image_shapes = [tuple(int(d) for d in shape) for shape in image_shapes]
        self.predicted_channels = list(predicted_channels or [shape[0] for shape in self.image_shapes])
        self.encoders, self.decoder_inputs, self.decoders = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        self.seed_shapes: list[tuple[int, int]] = []
        self.crops: list[tuple[int, int]] = []  # top, left of the H x W prediction in the decoder output
        latent_dims = []
        self.decoder_seed_channels = decoder_channels[0]
        for (channels_in, height, width), channels_out in zip(self.image_shapes, self.predicted_channels):
            padding = _encoder_padding(height, width, encoder_kernels, encoder_strides)
            layers: list[nn.Module] = []
            channels = channels_in
            for out_channels, kernel, stride, pad in zip(encoder_channels, encoder_kernels, encoder_strides, padding):
                layers += [nn.Conv2d(channels, out_channels, kernel, stride, padding=pad), nn.ReLU()]
                channels = out_channels
            encoder = nn.Sequential(*layers, nn.Flatten())
            with th.no_grad():
                latent_dims.append(encoder(th.zeros(1, channels_in, height, width)).shape[1])
            self.encoders.append(encoder)
            if not decode_images:
                continue
            (seed_h, out_h), (seed_w, out_w) = (_decoder_seed(size, decoder_kernels, decoder_strides) for size in (height, width))
            self.seed_shapes.append((seed_h, seed_w))  # Table I at 64x64: a 2x2 map grows to exactly 64
            self.crops.append(((out_h - height) // 2, (out_w - width) // 2))
            layers = []
            channels = decoder_channels[0]
            for out_channels, kernel, stride in zip(decoder_channels, decoder_kernels, decoder_strides):
                layers += [nn.ConvTranspose2d(channels, out_channels, kernel, stride), nn.ReLU()]
                channels = out_channels
            self.decoders.append(nn.Sequential(*layers, nn.Conv2d(channels, channels_out, 1)))
        self.physical_embedding = nn.Sequential(nn.Linear(physical_dim, embedding_dim), nn.ReLU())
        self.action_embedding = nn.Sequential(nn.Linear(action_dim, embedding_dim), nn.ReLU())
        self.next_physical = nn.Linear(embedding_dim, physical_dim)  # Table I: dense [3]
        posterior_dim = sum(latent_dims) + embedding_dim
        for seed_h, seed_w in self.seed_shapes:
            self.decoder_inputs.append(nn.Linear(posterior_dim, decoder_channels[0] * seed_h * seed_w))
        widths = [posterior_dim, *reward_hidden]
        reward_layers: list[nn.Module] = []
        for width_in, width_out in zip(widths[:-1], widths[1:]):
            reward_layers += [nn.Linear(width_in, width_out), nn.ReLU()]
        self.reward_head = nn.Sequential(*reward_layers, nn.Linear(widths[-1], 1))
        self.termination_head = nn.Linear(posterior_dim, 2) if learn_termination else None  # logit, terminal reward
        self.variance_head = None
        if learn_variance:  # built last and from a forked generator: everything else draws as without it
            with th.random.fork_rng(devices=[]):
                self.variance_head = nn.Sequential(
                    nn.Linear(posterior_dim, variance_hidden), nn.ReLU(), nn.Linear(variance_hidden, 3)
                )

    def crop(self, index: int, maps: th.Tensor) -> th.Tensor:
        """The centre H x W of decoder ``index``'s output (all of it at Table I's 64x64)."""
        top, left = self.crops[index]
        _, height, width = self.image_shapes[index]
        return maps[..., top : top + height, left : left + width]

    def forward(self, images: Sequence[th.Tensor], physical: th.Tensor, action: th.Tensor) -> tuple:
        """:param images: one ``(B, C, H, W)`` tensor in [0, 1] per image input; ``physical``, ``action``
            standardised / [-1, 1]
        :return: next-image logits per image input ``[(B, C_pred, H, W)]``, standardised physical
            change ``(B, P)``, standardised (continuation) reward ``(B,)``, termination logit and
            standardised terminal reward ``(B,)`` each (zeros without the head), and the raw
            log-variances of the image, physical and reward groups ``(B, 3)`` (``None`` without the head)"""
        code = self.physical_embedding(physical) * self.action_embedding(action)  # ref. [25]: multiplicative
        posterior = th.cat([encoder(image) for encoder, image in zip(self.encoders, images)] + [code], dim=1)  # Fig. 2
        image_logits = []
        for index, (decoder_input, decoder) in enumerate(zip(self.decoder_inputs, self.decoders)):
            seed = decoder_input(posterior).view(-1, self.decoder_seed_channels, *self.seed_shapes[index])
            image_logits.append(self.crop(index, decoder(seed)))
        reward = self.reward_head(posterior).squeeze(-1)
        terminal = (
            self.termination_head(posterior)
            if self.termination_head is not None
            else th.zeros_like(reward).unsqueeze(-1).expand(-1, 2)
        )
        log_variance = self.variance_head(posterior.detach()) if self.variance_head is not None else None
        return image_logits, self.next_physical(code), reward, terminal[..., 0], terminal[..., 1], log_variance


class ImageEnsembleModel(nn.Module):
    """N :class:`ImageMember` s evaluated in one grouped pass (eq. 5).

    :param observation_space: the paper's ``Dict(image=Box(0, 255, (1, 64, 64), uint8), physical=Box((3,)))``;
        or any channel-first uint8 image Box; or a Dict whose image keys (SB3's image spaces) each
        get an encoder/decoder and whose other Box keys form the physical state (module docstring)
    :param action_space: ``Box`` action space ([-1, 1] policy actions)
    :param ensemble_size: N (the paper: 5)
    :param seed: member ``n`` is initialised under ``torch.manual_seed(seed + n)``
    :param learn_termination: add a termination head (the chance of a terminal next state and the
        reward of a terminal transition); it predicts once D_E holds a terminal transition
    :param residual_image: predict the next image's logits as the current image's logits plus the
        decoder output (ours; the paper's Table I decodes the frame outright)
    :param frame_stack: frames stacked on the channel axis of every image (newest last, as SB3's
        ``VecFrameStack``): members predict the newest frame only and the stack is shifted
    :param learn_variance: learn each member's variance sigma_n^2 of eq. (16) per output group (ours;
        the paper fixes it, Sec. III-B): a head on the member's detached posterior predicts the log of
        the group's mean squared residual, trained by the Gaussian negative log-likelihood of the
        detached residual, so the means train by eq. (4) exactly as without it. :meth:`uncertainty`
        then adds the learned variances to each group's disagreement in place of the fixed variance
    :param variance_rows: which residuals fit a member's variance (``learn_variance``; ours): ``"in_bag"``,
        those of its own training batches; ``"out_of_bag"``, those of rows its bootstrap left out, which
        its mean never trained on, drawn by :func:`~sb3_uambrl.models.fit_ensemble` (a training loop of
        your own must call :meth:`variance_loss` on them; see :class:`~sb3_uambrl.models.VectorEnsembleModel`)
    :param uncertainty_groups: the output groups (of :meth:`group_names`) that sigma^2 of eq. (16) and the
        prediction error average over; ``None`` (default): all of them. ``("physical", "reward")`` (ours)
        leaves the image out, for rollouts in which nothing reads the decoder's frame (UAMBRLSAC's
        ``virtual_image="ego_motion"`` sets it): its disagreement then measures nothing a virtual
        transition holds
    :param image_head: decode the next frame (Table I's decoder, default); ``False`` (ours): members
        without a decoder predict the physical state and the reward only (groups ``physical`` and
        ``reward``) and :meth:`decode` holds the frames, for rollouts whose frames come from elsewhere
        (``virtual_image="ego_motion"``); it needs vector keys and refuses ``residual_image``
    :param carried_keys: Dict keys the members neither read nor predict (ours): a virtual next state carries the
        current state's value, so a rollout carries its start's, as the crash rule that reads them needs (the driving
        env's ``road_users`` boxes, :attr:`~sb3_uambrl.envs.footprint_crash.FootprintCrash.carried_keys`)
    :param member_kwargs: further :class:`ImageMember` arguments (layer sizes)
    """

    terminals_seen: th.Tensor  # buffers (register_buffer)
    image_scale: th.Tensor
    image_loss_scale: th.Tensor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        ensemble_size: int = 5,
        seed: int = 0,
        learn_termination: bool = True,
        residual_image: bool = False,
        frame_stack: int = 1,
        learn_variance: bool = False,
        variance_rows: str = "in_bag",
        uncertainty_groups: Sequence[str] | None = None,
        image_head: bool = True,
        carried_keys: Sequence[str] = (),
        **member_kwargs,
    ) -> None:
        super().__init__()
        for name, flag in (("learn_variance", learn_variance), ("image_head", image_head)):
            if not isinstance(flag, bool):
                raise ValueError(f"{name} must be True or False, got {flag!r}")
        if residual_image and not image_head:
            raise ValueError("residual_image shapes the decoder's output: with image_head=False there is no decoder")
        self.image_head = image_head
        variance_rows = checked_variance_rows(variance_rows)  # checked even where no variance is learned
        self.variance_rows = variance_rows if learn_variance else None
        self.residual_image = bool(residual_image)
        self.is_dict = isinstance(observation_space, spaces.Dict)
        subspaces: dict[Any, Any] = (
            dict(cast(spaces.Dict, observation_space).spaces) if self.is_dict else {None: observation_space}
        )
        unknown = sorted(set(carried_keys) - set(subspaces))
        if unknown:
            raise ValueError(f"carried_keys {unknown} are not keys of the observation space {observation_space}")
        self.carried_keys = list(carried_keys)
        self.image_keys = [key for key, space in subspaces.items() if is_image_space(space, check_channels=False)]
        self.image_keys = [key for key in self.image_keys if key not in self.carried_keys]
        self.vector_keys = [key for key in subspaces if key not in self.image_keys and key not in self.carried_keys]
        if not self.image_keys:
            raise ValueError(
                f"ImageEnsembleModel needs an image (a uint8 Box (C, H, W) in [0, 255]) or a Dict holding one, got "
                f"{observation_space}; for vector observations use VectorEnsembleModel (gymnasium's FlattenObservation "
                "turns a Dict of vectors into one)"
            )
        # the other keys as one flat physical vector, discrete ones one-hot (SB3's CombinedExtractor reads them so)
        self.codec = ObservationCodec(observation_space, self.vector_keys) if self.vector_keys else None
        self.image_shapes = [
            cast(ImageShape, tuple(int(d) for d in subspaces[key].shape)) for key in self.image_keys
        ]  # (C, H, W)
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, (int, np.integer)) or frame_stack < 1:
            raise ValueError(f"frame_stack must be an integer >= 1, got {frame_stack!r}")
        for key, (channels, _, _) in zip(self.image_keys, self.image_shapes):
            if channels % frame_stack:
                raise ValueError(f"image {key!r} has {channels} channels, not a stack of {frame_stack} frames")
        self.frame_stack = int(frame_stack)
        self.predicted_shapes = [(channels // self.frame_stack, h, w) for channels, h, w in self.image_shapes]
        self.vector_dims = self.codec.widths if self.codec is not None else []
        self.physical_dim = sum(self.vector_dims)
        if not (image_head or self.physical_dim):
            raise ValueError(f"image_head=False needs vector keys (a physical state) to predict, got {observation_space}")
        self.uncertainty_groups = self._checked_groups(uncertainty_groups)
        self.ensemble_size = ensemble_size
        self.learn_termination = learn_termination
        action_dim = int(np.prod(action_space.shape))
        members = []
        for member in range(ensemble_size):
            th.manual_seed(seed + member)  # Sec. III-B: each member from its own random seed
            members.append(
                ImageMember(
                    self.image_shapes,
                    [shape[0] for shape in self.predicted_shapes],
                    max(self.physical_dim, 1),
                    action_dim,
                    learn_termination=learn_termination,
                    learn_variance=learn_variance,
                    decode_images=image_head,
                    **member_kwargs,
                )
            )
        self._template = [copy.deepcopy(members[0]).to("meta")]  # stateless skeleton, kept out of state_dict
        stacked, _ = stack_module_state(members)
        self.member_parameters = nn.ParameterDict(
            {name.replace(".", ":"): nn.Parameter(value) for name, value in stacked.items()}
        )
        self.physical_normalizer = Normalizer(max(self.physical_dim, 1))
        self.target_normalizer = Normalizer(max(self.physical_dim, 1) + 1)  # physical change, (continuation) reward
        self.terminal_reward_normalizer = Normalizer(1)  # reward of terminal transitions (module docstring)
        self.register_buffer("terminals_seen", th.zeros((), dtype=th.bool))  # D_E held a terminal transition
        self.register_buffer("image_scale", th.ones(()))  # root mean per-pixel variance of real images, in [0, 1] units
        self.register_buffer("image_loss_scale", th.ones(()))  # mean per-pixel std: the pixel MSE's unit in eq. (4)
        self.pixel_counts = [int(np.prod(shape)) for shape in self.predicted_shapes]
        self.n_pixels = sum(self.pixel_counts) if image_head else 0  # predicted pixels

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

    def _split_obs(self, obs) -> tuple[list[th.Tensor], th.Tensor]:
        """The image inputs (in key order) and all vector keys flattened into one physical vector."""
        images = [obs[key] for key in self.image_keys] if self.is_dict else [obs]
        lead = images[0].shape[: images[0].dim() - 3]
        if not self.vector_keys:
            return images, th.zeros(*lead, 1, device=images[0].device)
        assert self.codec is not None  # set wherever there are vector keys
        return images, self.codec.encode(obs)

    def _newest_frames(self, image: th.Tensor, index: int) -> th.Tensor:
        """The channels a member predicts: the newest frame of a stack (all channels without one)."""
        return image[..., image.shape[-3] - self.predicted_shapes[index][0] :, :, :]

    def _run_members(self, images: list[th.Tensor], physical: th.Tensor, actions: th.Tensor, shared: bool) -> tuple:
        """All members' :meth:`ImageMember.forward` in one pass: convolutions member by member (members stacked
        on the channel axis, channels-last memory), dense layers as ``baddbmm``."""
        params, size = self._parameters_by_name(), self.ensemble_size
        template = self._template[0]
        batch = images[0].shape[-4]
        if shared:  # one batch for all members: the first convolution reads the same channels for each
            physical, actions = physical.expand(size, -1, -1), actions.expand(size, -1, -1)
        latents = []
        for index, image in enumerate(images):
            if not shared:  # (N, B, C, H, W) -> (B, N*C, H, W)
                image = image.transpose(0, 1).flatten(1, 2)
            maps = self._convolve(
                cast(nn.Sequential, template.encoders[index]),
                f"encoders.{index}",
                image.contiguous(memory_format=th.channels_last),
                params,
                first_groups=1 if shared else size,
            )
            latents.append(maps.reshape(batch, size, -1).transpose(0, 1))  # (N, B, latent), each member's Flatten order
        code = self._dense(template.physical_embedding, "physical_embedding", physical, params) * self._dense(
            template.action_embedding, "action_embedding", actions, params
        )  # ref. [25]: multiplicative
        posterior = th.cat([*latents, code], dim=-1)  # Fig. 2: physical code as posterior of the image
        image_logits = []
        for index, (seed_h, seed_w) in enumerate(template.seed_shapes):
            seed = self._dense(template.decoder_inputs[index], f"decoder_inputs.{index}", posterior, params)
            seed = seed.view(size, batch, template.decoder_seed_channels * seed_h * seed_w).transpose(0, 1)
            seed = seed.reshape(batch, -1, seed_h, seed_w).contiguous(memory_format=th.channels_last)
            maps = template.crop(
                index,
                self._convolve(
                    cast(nn.Sequential, template.decoders[index]), f"decoders.{index}", seed, params, first_groups=size
                ),
            )
            image_logits.append(maps.reshape(batch, size, *self.predicted_shapes[index]).transpose(0, 1))
        reward = self._dense(template.reward_head, "reward_head", posterior, params).squeeze(-1)
        if template.termination_head is not None:
            terminal = self._dense(template.termination_head, "termination_head", posterior, params)
        else:
            terminal = th.zeros_like(reward).unsqueeze(-1).expand(-1, -1, 2)
        physical_change = self._dense(template.next_physical, "next_physical", code, params)
        return image_logits, physical_change, reward, terminal[..., 0], terminal[..., 1], posterior

    def _variance_head(self, posterior: th.Tensor) -> th.Tensor | None:
        """The members' raw group log-variances ``(N, B, 3)`` from their posteriors (``None`` without the
        head); detached: the residual's variance does not train the means."""
        if self._template[0].variance_head is None:
            return None
        return self._dense(self._template[0].variance_head, "variance_head", posterior.detach(), self._parameters_by_name())

    @staticmethod
    def _convolve(layers: nn.Sequential, prefix: str, x: th.Tensor, params: dict[str, th.Tensor], first_groups: int) -> th.Tensor:
        """Run a member's convolution stack for all N members (weights ``(N, ...)``): ``x`` holds the members'
        inputs stacked on the channel axis, or (``first_groups=1``) one input all members read; the output stacks
        their maps on the channel axis. One member at a time: oneDNN's grouped convolution (``groups=N``) was
        slower on CPU in training steps, for the same values (docs/research/ensemble_throughput.md,
        ``tests/test_member_convolutions.py``)."""
        size = next(
            params[f"{prefix}.{index}.weight"].shape[0]
            for index, layer in enumerate(layers)
            if isinstance(layer, (nn.Conv2d, nn.ConvTranspose2d))
        )
        inputs = x.chunk(size, dim=1) if first_groups > 1 else [x] * size
        outputs = []
        for member, h in enumerate(inputs):
            h = h.contiguous(memory_format=th.channels_last)
            for index, layer in enumerate(layers):
                if isinstance(layer, nn.ReLU):
                    h = F.relu(h)
                elif not isinstance(layer, nn.Flatten):
                    convolve: Callable[..., th.Tensor] = F.conv_transpose2d if isinstance(layer, nn.ConvTranspose2d) else F.conv2d
                    h = convolve(
                        h,
                        params[f"{prefix}.{index}.weight"][member],
                        params[f"{prefix}.{index}.bias"][member],
                        stride=layer.stride,
                        padding=layer.padding,
                    )
            outputs.append(h)
        return th.cat(outputs, dim=1)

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

    def _raw_outputs(self, obs, actions: th.Tensor) -> tuple:
        images, physical = self._split_obs(obs)
        shared = images[0].dim() == 4  # (B, C, H, W): the same batch for every member
        images = [image.float() / 255.0 for image in images]
        physical = self.physical_normalizer.normalize(physical)
        image_logits, *rest = self._run_members(images, physical, actions.float(), shared)
        if self.residual_image:  # the decoder predicts the change of the (newest) frame, in logit space
            image_logits = [
                logits + th.logit(self._newest_frames(image, index).clamp(RESIDUAL_EPS, 1.0 - RESIDUAL_EPS))
                for index, (logits, image) in enumerate(zip(image_logits, images))
            ]
        return (image_logits, *rest)

    def _normalized(self, image_logits: list[th.Tensor], physical: th.Tensor, reward: th.Tensor) -> th.Tensor:
        """Concatenate [images / image_scale, physical, reward] into the (..., D) standardised vector."""
        images = [th.sigmoid(logits).flatten(-3) / self.image_scale for logits in image_logits]  # none without the head
        return th.cat([*images, physical, reward.unsqueeze(-1)], dim=-1)

    def _target_pixels(self, next_obs) -> th.Tensor:
        """The real next frames the members predict, in [0, 1], flattened and concatenated ``(..., n_pixels)``."""
        images, _ = self._split_obs(next_obs)
        return th.cat(
            [self._newest_frames(image, index).float().flatten(-3) / 255.0 for index, image in enumerate(images)], dim=-1
        )

    def no_change_image_mse(self, obs, next_obs) -> th.Tensor:
        """Per row ``(B,)``, the pixel MSE (in [0, 1]) of predicting that the newest frame does not change:
        the baseline of ``image_mse`` (on a 64×64 semantic view most of a step's change is sub-pixel
        edge snapping, ``benchmarks/frame_change.py``)."""
        return ((self._target_pixels(obs) - self._target_pixels(next_obs)) ** 2).mean(dim=-1)

    # ------------------------------------------------------------------ the ensemble-model interface
    @th.no_grad()
    def fit_normalizers(self, obs, actions: th.Tensor, next_obs, rewards: th.Tensor, terminals: th.Tensor | None = None) -> None:
        """Statistics of the real data: physical states, their changes, rewards, pixel spread (with the decoder); with
        ``terminals`` and a termination head, the continuation reward's from the continuing rows and the
        terminal reward's from the terminal rows (module docstring)."""
        _, physical = self._split_obs(obs)
        _, next_physical = self._split_obs(next_obs)
        rewards = rewards.float().reshape(-1)
        self.physical_normalizer.fit(physical)
        self.target_normalizer.fit(th.cat([next_physical - physical, rewards.unsqueeze(1)], dim=1))
        self.terminal_reward_normalizer.fit(rewards.unsqueeze(1))
        terminal = self._terminal_rows(terminals, rewards)
        self.terminals_seen.fill_(bool(terminal.any()))
        if terminal.any() and (~terminal).any():
            continuing = rewards[~terminal]
            self.target_normalizer.mean[-1] = continuing.mean()
            self.target_normalizer.std[-1] = continuing.std(unbiased=False).clamp_min(self.target_normalizer.min_std)
            self.terminal_reward_normalizer.mean.fill_(float(rewards[terminal].mean()))  # unit: the std of all rewards
        rows = th.randperm(len(rewards), device=rewards.device)[:4096]  # drawn with or without a decoder: the same streams
        if not self.image_head:  # the pixel statistics scale the decoder's output and loss only
            return
        sample = self._target_pixels({key: value[rows] for key, value in next_obs.items()} if self.is_dict else next_obs[rows])
        self.image_scale.copy_(sample.var(dim=0, unbiased=False).mean().sqrt().clamp_min(1e-3))  # mean prediction: error 1
        self.image_loss_scale.copy_(sample.std(dim=0, unbiased=False).mean().clamp_min(1e-3))

    def _terminal_rows(self, terminals: th.Tensor | None, rewards: th.Tensor) -> th.Tensor:
        """Rows whose reward the terminal head models (none without the head or the flags)."""
        if terminals is None or not self.learn_termination:
            return th.zeros(rewards.shape, dtype=th.bool, device=rewards.device)
        return terminals.reshape(rewards.shape) > 0.5

    def _terminal_rewards(self, terminal_reward: th.Tensor) -> th.Tensor | None:
        """The terminal head's output in reward units (``None`` until D_E held a terminal)."""
        if not (self.learn_termination and self.terminals_seen):
            return None
        return self.terminal_reward_normalizer.denormalize(terminal_reward.unsqueeze(-1)).squeeze(-1)

    def _group_log_variances(self, raw: th.Tensor | None) -> th.Tensor | None:
        """The variance head's ``(..., 3)`` output bounded, one column per group of :meth:`group_names`."""
        if raw is None:
            return None
        bounded = bounded_log_variance(raw)  # columns: image, physical, reward
        return bounded[..., [ALL_GROUPS.index(name) for name in self.group_names()]]

    def forward(self, obs, actions: th.Tensor) -> EnsemblePrediction:
        """All members' predictions; ``log_variances`` (``learn_variance``) are per output group ``(N, B, G)``."""
        image_logits, physical, reward, terminal_logits, terminal_reward, posterior = self._raw_outputs(obs, actions)
        normalized = self._normalized(image_logits, physical, reward)
        log_variances = self._group_log_variances(self._variance_head(posterior))
        terminal_rewards = self._terminal_rewards(terminal_reward)
        if terminal_rewards is None:  # no terminal in D_E yet: none predicted
            return EnsemblePrediction(normalized, None, log_variances=log_variances)
        return EnsemblePrediction(normalized, terminal_logits, terminal_rewards, log_variances)

    def group_names(self) -> list[str]:
        """Names of the output groups sigma^2 and the error average over (physical only with vector keys)."""
        present = {"image": self.image_head, "physical": bool(self.physical_dim), "reward": True}
        return [name for name in ALL_GROUPS if present[name]]

    def _checked_groups(self, groups: Sequence[str] | None) -> tuple[str, ...]:
        """``groups`` as a tuple in :meth:`group_names` order (``None``: all), else a ``ValueError``."""
        names = self.group_names()
        if groups is None:
            return tuple(names)
        if isinstance(groups, str) or not all(isinstance(group, str) for group in groups):
            raise ValueError(f"uncertainty_groups must be a list of group names from {names}, got {groups!r}")
        unknown = sorted(set(groups) - set(names))
        if unknown or not groups:
            raise ValueError(f"uncertainty_groups must be a non-empty subset of {names}, got {list(groups)!r}")
        return tuple(name for name in names if name in groups)

    def _group_means(self, per_output: th.Tensor) -> th.Tensor:
        """Each group's mean, stacked (``(..., D) -> (G, ...)``, groups as :meth:`group_names`)."""
        groups = {
            "image": per_output[..., : self.n_pixels],
            "physical": per_output[..., self.n_pixels : -1],
            "reward": per_output[..., -1:],
        }
        return th.stack([groups[name].mean(dim=-1) for name in self.group_names()])

    def _uncertainty_mean(self, group_means: th.Tensor) -> th.Tensor:
        """Mean over the :attr:`uncertainty_groups` of ``(G, ...)`` group means."""
        rows = [index for index, name in enumerate(self.group_names()) if name in self.uncertainty_groups]
        return group_means[rows].mean(dim=0)

    def _group_mean(self, per_output: th.Tensor) -> th.Tensor:
        """Mean over the :attr:`uncertainty_groups` of each group's mean (``(..., D) -> (...)``)."""
        return self._uncertainty_mean(self._group_means(per_output))

    def uncertainty(self, prediction: EnsemblePrediction, member_variance: float = 0.0) -> th.Tensor:
        """sigma^2 of eq. (16) per row: mean over the :attr:`uncertainty_groups` (default: image, physical
        and reward) of each group's mean standardised variance (see the module docstring); learned
        variances (``learn_variance``) replace the fixed ``member_variance``."""
        if prediction.log_variances is None:
            return self._group_mean(ensemble_mean_variance(prediction.normalized, member_variance)[1])
        disagreement = self._group_means(ensemble_mean_variance(prediction.normalized)[1])  # (G, B)
        return self._uncertainty_mean(disagreement + prediction.log_variances.exp().mean(dim=0).T)

    def _change_target(self, obs, next_obs, rewards: th.Tensor) -> th.Tensor:
        _, physical = self._split_obs(obs)
        _, next_physical = self._split_obs(next_obs)
        return self.target_normalizer.normalize(th.cat([next_physical - physical, rewards.float().unsqueeze(-1)], dim=-1))

    def prediction_error(
        self,
        prediction: EnsemblePrediction,
        obs,
        next_obs,
        rewards: th.Tensor,
        by_group: bool = False,
        terminals: th.Tensor | None = None,
    ) -> th.Tensor:
        """Squared error of the ensemble mean (eq. 15) per row, in the units of :meth:`uncertainty` (``(B,)``;
        ``by_group``: per group of :meth:`group_names`, ``(G, B)``). With ``terminals``, the reward of a
        terminal row is scored against the terminal-reward output, in its own units."""
        terminal_rewards = None if prediction.terminal_rewards is None else prediction.terminal_rewards.mean(dim=0)
        squared = self._squared_residuals(prediction.normalized.mean(dim=0), terminal_rewards, obs, next_obs, rewards, terminals)
        return self._group_means(squared) if by_group else self._group_mean(squared)

    def _squared_residuals(
        self,
        normalized: th.Tensor,
        terminal_rewards: th.Tensor | None,
        obs,
        next_obs,
        rewards: th.Tensor,
        terminals: th.Tensor | None,
    ) -> th.Tensor:
        """Per-output squared error of a standardised prediction ``(..., B, D)`` (the ensemble mean, or
        each member's on its own rows), a terminal row's reward against ``terminal_rewards`` in its units."""
        change = self._change_target(obs, next_obs, rewards)
        n_change = normalized.shape[-1] - self.n_pixels  # no vector keys: the reward alone
        pixels = [self._target_pixels(next_obs) / self.image_scale] if self.image_head else []
        target = th.cat([*pixels, change[..., change.shape[-1] - n_change :]], dim=-1)
        squared = (normalized - target) ** 2
        terminal = self._terminal_rows(terminals, rewards.float())
        if terminal.any() and terminal_rewards is not None:  # none before D_E held a terminal
            normalize = lambda r: self.terminal_reward_normalizer.normalize(r.unsqueeze(-1)).squeeze(-1)  # noqa: E731
            terminal_error = (normalize(terminal_rewards) - normalize(rewards.float())) ** 2
            squared[..., -1] = th.where(terminal, terminal_error, squared[..., -1])
        return squared

    def decode(self, obs, normalized: th.Tensor) -> tuple[dict[str, th.Tensor] | th.Tensor, th.Tensor]:
        """One standardised prediction per row -> next observation (uint8-valued images, stacks shifted
        by one frame) and reward."""
        images, physical = self._split_obs(obs)
        if self.image_head:
            pixels = th.round((normalized[:, : self.n_pixels] * self.image_scale).clamp(0.0, 1.0) * 255.0)
            newest = [
                frames.reshape(len(normalized), *shape)
                for frames, shape in zip(pixels.split(self.pixel_counts, dim=1), self.predicted_shapes)
            ]
        else:  # no decoder: the newest frames are held
            newest = [self._newest_frames(image, index).float() for index, image in enumerate(images)]
        next_images = []
        for index, frames in enumerate(newest):
            kept = images[index][:, frames.shape[1] :].to(frames.dtype)  # a stack drops its oldest frame
            next_images.append(th.cat([kept, frames], dim=1))
        change = self.target_normalizer.denormalize(normalized[:, self.n_pixels :])
        reward = change[:, -1]
        if not self.is_dict:
            return next_images[0], reward
        next_obs = dict(zip(self.image_keys, next_images))
        if self.vector_keys:
            blocks = []
            for values, current in zip(
                (physical + change[:, :-1]).split(self.vector_dims, dim=1), physical.split(self.vector_dims, dim=1)
            ):
                newest = values.shape[1] // self.frame_stack
                if self.frame_stack > 1 and values.shape[1] % self.frame_stack == 0:  # VecFrameStack stacks (Box) vectors too
                    values = th.cat([current[:, newest:], values[:, values.shape[1] - newest :]], dim=1)
                blocks.append(values)
            assert self.codec is not None  # set wherever there are vector keys
            next_obs.update(self.codec.decode(th.cat(blocks, dim=1)))  # a discrete key: its best-scoring category
        next_obs.update({key: obs[key] for key in self.carried_keys})
        return {key: next_obs[key] for key in obs}, reward

    @property
    def can_hold_frames(self) -> bool:
        """Whether :meth:`hold_frames` applies: a Dict with vector keys, which change while the frames stay."""
        return self.is_dict and bool(self.vector_keys)

    def hold_frames(self, obs: dict[str, th.Tensor], next_obs: dict[str, th.Tensor]) -> dict[str, th.Tensor]:
        """``next_obs`` with every image key's newest frame held at ``obs``'s (a stack still shifts by one
        frame, its newest repeated): the virtual frame of ``virtual_image="held"`` rollouts (ours), whose
        vector keys and reward stay predicted."""
        if not self.can_hold_frames:
            raise ValueError("held frames need a Dict observation with a vector key: without one the held state never changes")
        held = dict(next_obs)
        for index, key in enumerate(self.image_keys):
            newest = self._newest_frames(obs[key], index)
            kept = obs[key][:, newest.shape[1] :]  # a stack drops its oldest frame
            held[key] = th.cat([kept, newest], dim=1).to(next_obs[key].dtype)
        return held

    def loss(
        self, obs, actions: th.Tensor, next_obs, rewards: th.Tensor, terminals: th.Tensor
    ) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """Eq. (4) per member on ``(N, B, ...)`` batches: image, physical and reward MSE (+ BCE); with the
        termination head the reward MSE covers the continuing rows and ``terminal_reward_mse`` the terminal ones.
        With ``learn_variance`` and ``variance_rows="in_bag"`` it adds the variance NLL on the same rows;
        out-of-bag variances train in :func:`~sb3_uambrl.models.fit_ensemble` through :meth:`variance_loss`."""
        image_logits, physical_change, reward, terminal_logits, terminal_reward, posterior = self._raw_outputs(obs, actions)
        log_variance = self._variance_head(posterior)
        target = self._change_target(obs, next_obs, rewards)
        terminal = self._terminal_rows(terminals, rewards.float()).float()
        continuing = 1.0 - terminal
        masked_mean = lambda values, mask: (values * mask).sum(dim=1) / mask.sum(dim=1).clamp_min(1.0)  # noqa: E731
        parts = {"reward_mse": masked_mean((reward - target[..., -1]) ** 2, continuing)}
        total = parts["reward_mse"]
        if self.image_head:
            predicted = th.cat([th.sigmoid(logits).flatten(-3) for logits in image_logits], dim=-1)
            parts["image_mse"] = ((predicted - self._target_pixels(next_obs)) ** 2).mean(dim=(1, 2))
            total = total + parts["image_mse"] / self.image_loss_scale**2
        if self.physical_dim:
            parts["state_mse"] = ((physical_change - target[..., :-1]) ** 2).mean(dim=(1, 2))
            total = total + parts["state_mse"]
        if self.learn_termination:
            parts["terminal_bce"] = F.binary_cross_entropy_with_logits(terminal_logits, terminals.float(), reduction="none").mean(
                dim=1
            )
            terminal_target = self.terminal_reward_normalizer.normalize(rewards.float().unsqueeze(-1)).squeeze(-1)
            parts["terminal_reward_mse"] = masked_mean((terminal_reward - terminal_target) ** 2, terminal)
            total = total + parts["terminal_bce"] + parts["terminal_reward_mse"]
        if log_variance is not None:
            parts["eq4_loss"] = total  # what early stopping reads (evaluate_loss)
            if self.variance_rows == "in_bag":
                parts["variance_nll"] = self._group_variance_nll(
                    image_logits, physical_change, reward, log_variance, obs, next_obs, rewards, continuing
                )
                total = total + parts["variance_nll"]
        return total, parts

    def variance_loss(self, obs, actions: th.Tensor, next_obs, rewards: th.Tensor, terminals: th.Tensor) -> th.Tensor:
        """The variance head's Gaussian NLL of the members' (detached) group residuals on ``(N, B, ...)``
        rows, per member ``(N,)``: with ``variance_rows="out_of_bag"``, rows each member never trained on."""
        with th.no_grad():  # the means' outputs only feed the detached residual
            image_logits, physical_change, reward, _, _, posterior = self._raw_outputs(obs, actions)
        continuing = 1.0 - self._terminal_rows(terminals, rewards.float()).float()
        return self._group_variance_nll(
            image_logits, physical_change, reward, self._variance_head(posterior), obs, next_obs, rewards, continuing
        )

    def _group_variance_nll(
        self, image_logits, physical_change, reward, log_variance, obs, next_obs, rewards: th.Tensor, continuing: th.Tensor
    ) -> th.Tensor:
        """Gaussian NLL of each group's detached mean squared residual, per member ``(N,)``; the reward
        group covers continuing rows only, as the continuation reward and calibration do."""
        with th.no_grad():
            squared = self._squared_residuals(
                self._normalized(image_logits, physical_change, reward), None, obs, next_obs, rewards, None
            )
            residual = self._group_means(squared).permute(1, 2, 0)  # (N, B, G)
        nll = variance_nll(cast(th.Tensor, self._group_log_variances(log_variance)), residual)  # a model with the variance head
        weight = th.ones_like(nll)
        weight[..., -1] = continuing
        return (nll * weight).sum(dim=(1, 2)) / weight.sum(dim=(1, 2))
