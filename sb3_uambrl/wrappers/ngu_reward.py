"""The NGU novelty reward r_NGU of Sec. V-C, eq. (26), with the networks of Table II.

A fixed, randomly initialised network f(.|phi) and an adjustable network f(.) embed the 64x64
image of s_{t+1}; the adjustable one is trained online to reproduce the fixed one on the states
the agent visits (random network distillation, the "life-long novelty" of NGU, ref. [30]), so the
distance between the two outputs shrinks on states seen often and stays large on unseen ones.

Where the paper is silent or, as printed, unsound, this module decides:

- Eq. (26) as printed divides ``||f(s|phi) - f(s)||_1 - E[f(s|phi)]`` by ``sigma[f(s|phi)]``: the
  mean and spread of the fixed network's *output*, a vector in an unrelated unit. NGU (ref. [30])
  normalises the novelty *distance* by its own running mean and standard deviation; that is what
  is implemented: ``z = (e - mean(e)) / std(e)`` with SB3's ``RunningMeanStd`` over all novelties
  computed so far, and ``r_NGU = min([z]^+ + 1, L)``.
- The paper calls the two networks "identically initialized". With identical weights the
  distance is 0 and its gradient vanishes, so f(.) would never move and r_NGU would be the constant
  1; the networks are therefore initialised independently (seeds ``seed`` and ``seed + 1``).
- Training of f(.): Adam, mean squared error to f(.|phi) on uniform mini-batches from a bounded
  ring memory of visited images (NGU/RND use the squared error); ``gradient_steps`` updates every
  ``train_freq`` env steps once the memory holds ``learning_starts`` images.
- r_NGU >= 1 on every step (eq. (26) adds 1), so with ``weight > 0`` it also acts as a survival
  bonus in tasks where a crash ends the episode. ``centered=True`` returns ``r_NGU - 1`` instead.
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space_channels_first
from stable_baselines3.common.running_mean_std import RunningMeanStd

from sb3_uambrl.wrappers.ngu_networks import NGUEmbeddingNet
from sb3_uambrl.wrappers.reward_terms import add_reward_term

_STATE_VERSION = 1


class NGUReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Add the NGU novelty term r_NGU of eq. (26) to the env's reward.

    The reward returned is ``reward + weight * r_NGU(s_{t+1})``. Every step's ``info`` gains
    ``r_ngu`` (the weighted term added), ``ngu_bonus`` (r_NGU in [1, L]), ``ngu_novelty`` (the raw
    distance ``||f(s|phi) - f(s)||_1``), ``r_objective`` (the incoming reward, if no inner wrapper
    set it) and ``r_total`` (the reward returned).

    Set ``training = False`` (e.g. on an evaluation env) to compute the reward without updating
    the memory, the normaliser or f(.).

    :param env: environment with a 3-D image observation (Box, channel-first like the driving
        scenarios' ``(1, 64, 64)`` or channel-last), or a Dict observation holding one under
        ``image_key``.
    :param weight: weight of r_NGU in the total reward of eq. (27) (finite).
    :param L: the clip of eq. (26) ("a regularization term"; NGU's maximum reward scaling, 5 in
        ref. [30]), >= 1.
    :param image_key: key of the image in a Dict observation (ignored for a Box observation).
    :param learning_rate: Adam learning rate of the adjustable network f(.) (the paper gives none;
        1e-4 as RND/NGU and Table III's l_r), > 0.
    :param batch_size: mini-batch size of each update of f(.) (Table III's B_RL = 64), >= 1.
    :param memory_size: capacity of the ring memory of visited images (bounded: 64x64 uint8 images
        take 4 KiB each), >= batch_size.
    :param train_freq: update f(.) every ``train_freq`` env steps, >= 1 (the paper gives none; 4,
        as SB3's DQN, because one update of batch 64 costs ~10 ms on one CPU core, far more
        than an env step).
    :param gradient_steps: Adam steps per update, >= 0 (0 freezes f(.)).
    :param learning_starts: images in memory before the first update (default ``batch_size``), >= 1.
    :param features_dim: output features of both networks (Table II: 128), >= 1.
    :param centered: return ``r_NGU - 1`` (in [0, L - 1]) instead of eq. (26)'s ``r_NGU``.
    :param seed: seed of both networks' initialisation and of the mini-batch sampling; ``None``
        draws one from torch's global generator (so ``set_random_seed`` makes it reproducible).
    :param device: torch device of the networks.
    """

    def __init__(
        self,
        env: gym.Env,
        weight: float = 1.0,
        L: float = 5.0,  # noqa: N803 (the paper's symbol)
        image_key: str = "image",
        learning_rate: float = 1e-4,
        batch_size: int = 64,
        memory_size: int = 10_000,
        train_freq: int = 4,
        gradient_steps: int = 1,
        learning_starts: int | None = None,
        features_dim: int = 128,
        centered: bool = False,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        gym.Wrapper.__init__(self, env)
        weight, L, learning_rate = float(weight), float(L), float(learning_rate)
        if not math.isfinite(weight):
            raise ValueError(f"NGUReward: weight must be finite, got {weight}")
        if not (math.isfinite(L) and L >= 1.0):
            raise ValueError(f"NGUReward: L (the clip of eq. (26)) must be a finite number >= 1, got {L}")
        if not (math.isfinite(learning_rate) and learning_rate > 0.0):
            raise ValueError(f"NGUReward: learning_rate must be > 0, got {learning_rate}")
        learning_starts = batch_size if learning_starts is None else learning_starts
        for name, value, low in (
            ("batch_size", batch_size, 1),
            ("memory_size", memory_size, 1),
            ("train_freq", train_freq, 1),
            ("gradient_steps", gradient_steps, 0),
            ("learning_starts", learning_starts, 1),
            ("features_dim", features_dim, 1),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"NGUReward: {name} must be an integer >= {low}, got {value!r}")
        if memory_size < batch_size:
            raise ValueError(f"NGUReward: memory_size ({memory_size}) must be >= batch_size ({batch_size})")
        if learning_starts > memory_size:
            raise ValueError(f"NGUReward: learning_starts ({learning_starts}) must be <= memory_size ({memory_size})")

        image_space = self._find_image_space(env.observation_space, image_key)
        self.image_key = image_key
        self._dict_obs = isinstance(env.observation_space, spaces.Dict)
        self._channels_first = is_image_space_channels_first(image_space)
        shape = image_space.shape
        self._image_shape = tuple(int(d) for d in (shape if self._channels_first else (shape[2], shape[0], shape[1])))
        self._uint8 = image_space.dtype == np.uint8
        self._pixel_scale = 255.0 if self._uint8 else 1.0  # uint8 pixels -> [0, 1]

        self.weight = weight
        self.L = L
        self.learning_rate = learning_rate
        self.batch_size = int(batch_size)
        self.memory_size = int(memory_size)
        self.train_freq = int(train_freq)
        self.gradient_steps = int(gradient_steps)
        self.learning_starts = int(learning_starts)
        self.features_dim = int(features_dim)
        self.centered = bool(centered)
        self.device = torch.device(device)
        self.training = True

        if seed is None:
            seed = int(torch.randint(0, 2**31 - 1, (1,)).item())
        self.seed = int(seed)
        channels, height, width = self._image_shape
        with torch.random.fork_rng(devices=[]):  # seeded without touching the global generator
            torch.manual_seed(self.seed)
            self.target_net = NGUEmbeddingNet(channels, height, width, self.features_dim)  # f(.|phi)
            torch.manual_seed(self.seed + 1)
            self.predictor_net = NGUEmbeddingNet(channels, height, width, self.features_dim)  # f(.)
        self.target_net.to(self.device).requires_grad_(False).eval()
        self.predictor_net.to(self.device)
        self.optimizer = torch.optim.Adam(self.predictor_net.parameters(), lr=self.learning_rate)
        self._generator = torch.Generator().manual_seed(self.seed + 2)

        self.novelty_rms = RunningMeanStd(shape=())  # running mean/std of the novelty distance
        memory_dtype = torch.uint8 if self._uint8 else torch.float32
        self._memory = torch.zeros((self.memory_size, *self._image_shape), dtype=memory_dtype)
        self._memory_pos = 0
        self._memory_fill = 0
        self.num_steps = 0
        self.last_loss = float("nan")
        # the resolved seed is recorded, so a wrapper rebuilt from env.spec has the same networks
        gym.utils.RecordConstructorArgs.__init__(
            self,
            weight=weight,
            L=L,
            image_key=image_key,
            learning_rate=learning_rate,
            batch_size=batch_size,
            memory_size=memory_size,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            learning_starts=learning_starts,
            features_dim=features_dim,
            centered=centered,
            seed=self.seed,
            device=str(self.device),
        )
        self._restart_state = copy.deepcopy(self.state_dict())  # what a seeded reset returns to

    # ------------------------------------------------------------------ observation handling
    @staticmethod
    def _find_image_space(space: spaces.Space, image_key: str) -> spaces.Box:
        if isinstance(space, spaces.Dict):
            if image_key not in space.spaces:
                raise ValueError(
                    f"NGUReward: image_key {image_key!r} is not in the Dict observation (keys: {list(space.spaces)})"
                )
            space = space.spaces[image_key]
        if not isinstance(space, spaces.Box) or len(space.shape) != 3:
            raise ValueError(f"NGUReward needs a 3-D image Box (e.g. (1, 64, 64) uint8, Table II), got {space}")
        return space

    def _images(self, obs: Any) -> torch.Tensor:
        """One observation -> a (1, C, H, W) tensor in the memory's dtype."""
        image = obs[self.image_key] if self._dict_obs else obs
        tensor = torch.as_tensor(np.asarray(image))
        if not self._channels_first:
            tensor = tensor.permute(2, 0, 1)
        return tensor.reshape(1, *self._image_shape).to(self._memory.dtype)

    def _embedding_input(self, images: torch.Tensor) -> torch.Tensor:
        return images.to(self.device, torch.float32) / self._pixel_scale

    # ------------------------------------------------------------------ eq. (26)
    @torch.no_grad()
    def _novelty_of(self, images: torch.Tensor) -> np.ndarray:
        x = self._embedding_input(images)
        # eq. (26): novelty = ||f(s|phi) - f(s)||_1
        return (self.target_net(x) - self.predictor_net(x)).abs().sum(dim=1).cpu().numpy().astype(np.float64)

    def novelty(self, obs: Any) -> float:
        """The raw novelty ``||f(s|phi) - f(s)||_1`` of one observation, without side effects.

        :param obs: an observation of the wrapped env.
        :return: the L1 distance between the two networks' embeddings.
        """
        return float(self._novelty_of(self._images(obs))[0])

    def bonus(self, novelty: float | np.ndarray) -> float | np.ndarray:
        """r_NGU of eq. (26) for a raw novelty (or an array of them), under the current normaliser.

        :param novelty: raw novelty distance(s).
        :return: ``min([(novelty - mean) / std]^+ + 1, L)`` (minus 1 if ``centered``), a float for a float.
        """
        std = math.sqrt(float(self.novelty_rms.var)) + 1e-8
        z = (np.asarray(novelty, dtype=np.float64) - float(self.novelty_rms.mean)) / std  # the distance's own running stats
        r_ngu = np.minimum(np.maximum(z, 0.0) + 1.0, self.L)  # eq. (26): min([z]^+ + 1, L)
        r_ngu = r_ngu - 1.0 if self.centered else r_ngu
        return float(r_ngu) if r_ngu.ndim == 0 else r_ngu

    def reward_terms(self, observations: Any) -> np.ndarray:
        """The term this wrapper would add, ``weight * r_NGU(s)``, for a batch of observations, under the
        current networks and normaliser and without side effects (the virtual states of a model's
        rollouts get it this way; see ``UAMBRLSAC(virtual_data_kwargs={"novelty_reward": ...})``).

        :param observations: a batch ``(B, *image_shape)`` of images (array or tensor, uint8-valued), or a
            Dict batch holding one under ``image_key``; a frame stack along the channel axis is cut to its
            newest frame.
        :return: ``(B,)`` float64 array.
        """
        images = observations[self.image_key] if isinstance(observations, dict) else observations
        images = torch.as_tensor(np.asarray(images) if not isinstance(images, torch.Tensor) else images)
        if not self._channels_first:
            images = images.movedim(-1, 1)
        channels = self._image_shape[0]
        if images.ndim != 4 or images.shape[2:] != self._image_shape[1:] or images.shape[1] % channels:
            raise ValueError(f"NGUReward.reward_terms: expected a batch of {self._image_shape} images, got {tuple(images.shape)}")
        images = images[:, -channels:]  # VecFrameStack puts the newest frame last
        return self.weight * np.atleast_1d(self.bonus(self._novelty_of(images)))

    # ------------------------------------------------------------------ online training of f(.)
    def _remember(self, images: torch.Tensor) -> None:
        self._memory[self._memory_pos] = images[0]
        self._memory_pos = (self._memory_pos + 1) % self.memory_size
        self._memory_fill = min(self._memory_fill + 1, self.memory_size)

    def _train(self) -> None:
        for _ in range(self.gradient_steps):
            idx = torch.randint(0, self._memory_fill, (self.batch_size,), generator=self._generator)
            x = self._embedding_input(self._memory[idx])
            with torch.no_grad():
                target = self.target_net(x)
            loss = F.mse_loss(self.predictor_net(x), target)  # distil f(.|phi) into f(.) on visited states
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            self.last_loss = float(loss.item())

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env. While ``training``, a seeded reset also restarts the novelty learning
        (networks, optimizer, normaliser, memory) from its state at construction or at the last
        :meth:`load_state_dict`, so seeded resets give identical rewards (gymnasium's contract; SB3
        seeds only the first reset); it warns when that discards learning. With ``training = False``
        nothing changes, so seeded resets are reproducible as they are."""
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None and self.training:
            discarded = self.num_steps - int(self._restart_state["num_steps"])
            if discarded > 0:
                warnings.warn(
                    f"NGUReward: reset(seed=...) restarts the novelty learning and discards {discarded} steps of it "
                    "(reset without a seed keeps learning; save_state() keeps it for later)",
                    stacklevel=2,
                )
            self.load_state_dict(self._restart_state)
        if self.training:
            self._remember(self._images(obs))  # s_0 is a visited state too
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        images = self._images(obs)
        novelty = self._novelty_of(images)
        if self.training:
            self.novelty_rms.update(novelty)
            self._remember(images)
            self.num_steps += 1
            if self.num_steps % self.train_freq == 0 and self._memory_fill >= self.learning_starts:
                self._train()
        bonus = self.bonus(float(novelty[0]))
        term = self.weight * bonus
        info["ngu_bonus"] = bonus
        info["ngu_novelty"] = float(novelty[0])
        total = add_reward_term(info, float(reward), "r_ngu", term)  # eq. (27): ... + r_NGU
        return obs, total, terminated, truncated, info

    # ------------------------------------------------------------------ save / restore
    def state_dict(self) -> dict[str, Any]:
        """Everything that determines future rewards: both networks, the optimizer, the
        normaliser, the memory (contents, size, write position), the step counter and the
        mini-batch generator. Holds only tensors and Python scalars (``torch.load(weights_only=True)``).
        """
        return {
            "version": _STATE_VERSION,
            "image_shape": list(self._image_shape),
            "features_dim": self.features_dim,
            "memory_size": self.memory_size,
            "target_net": self.target_net.state_dict(),
            "predictor_net": self.predictor_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "novelty_rms": {
                "mean": float(self.novelty_rms.mean),
                "var": float(self.novelty_rms.var),
                "count": float(self.novelty_rms.count),
            },
            "memory": self._memory[: self._memory_fill].clone(),
            "memory_pos": self._memory_pos,
            "num_steps": self.num_steps,
            "generator": self._generator.get_state(),
            "seed": self.seed,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (same image shape, features and memory size).

        :param state: the dictionary returned by :meth:`state_dict`.
        """
        if state.get("version") != _STATE_VERSION:
            raise ValueError(f"NGUReward: unknown state version {state.get('version')!r}")
        for key, mine in (
            ("image_shape", list(self._image_shape)),
            ("features_dim", self.features_dim),
            ("memory_size", self.memory_size),
        ):
            if state[key] != mine:
                raise ValueError(f"NGUReward: saved {key} {state[key]} does not match this wrapper's {mine}")
        memory = state["memory"]
        if memory.shape[1:] != self._memory.shape[1:] or memory.dtype != self._memory.dtype:
            raise ValueError("NGUReward: saved memory has another image shape or dtype")
        self.target_net.load_state_dict(state["target_net"])
        self.predictor_net.load_state_dict(state["predictor_net"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))  # Adam must not share tensors with `state`
        rms = state["novelty_rms"]
        self.novelty_rms.mean = np.float64(rms["mean"])  # type: ignore[assignment]  # SB3 says ndarray; its own updates of shape () store np.float64
        self.novelty_rms.var = np.float64(rms["var"])  # type: ignore[assignment]  # as mean
        self.novelty_rms.count = float(rms["count"])
        self._memory.zero_()
        self._memory[: memory.shape[0]] = memory
        self._memory_fill = int(memory.shape[0])
        self._memory_pos = int(state["memory_pos"])
        self.num_steps = int(state["num_steps"])
        self._generator.set_state(state["generator"])
        self.seed = int(state["seed"])
        if state is not self._restart_state:  # a seeded reset comes back here, not to the constructor's state
            self._restart_state = copy.deepcopy(state)  # the caller's tensors may be another wrapper's live ones

    def save_state(self, path: str | os.PathLike[str]) -> None:
        """Write :meth:`state_dict` to ``path`` with ``torch.save``.

        :param path: file to write.
        """
        torch.save(self.state_dict(), path)

    def load_state(self, path: str | os.PathLike[str]) -> None:
        """Read a file written by :meth:`save_state` (``weights_only=True``) and restore it.

        :param path: file to read.
        """
        self.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
