"""Imitation learning baseline (Sec. VI, IL [34]): behaviour cloning of the PI expert.

The paper feeds "the control sequences corresponding to the state variables" of a PI controller with
prior knowledge to an IL agent trained on scenario (a), and tests it on all three scenarios
(Figs. 6-8). Here:

- demonstrations: :class:`~sb3_uambrl.baselines.pi_expert.PIExpert` drives ``episodes`` episodes of
  the training scenario; every observation is stored with the expert's steering. With
  ``noise_std`` > 0 the *executed* action is the expert's plus Gaussian noise while the *label* stays
  the expert's (DART, Laskey et al. 2017): the demonstrations then show how to recover from small
  deviations, which plain behaviour cloning never sees. The paper does not say; 0 gives plain BC.
- the policy is the Table III actor inside this package's :class:`~sb3_uambrl.uambrl.policies.PaperCnnPolicy`
  (SB3's ``SACPolicy``: ``predict``, ``save``/``load``; the critic is built and left untrained), so
  evaluation code treats it like the RL policies and it can warm-start SAC/UA-MBRL
  (``model.policy.load_state_dict(bc.state_dict())``);
- training: mean squared error between the actor's deterministic action (tanh of its mean) and the
  expert's, Adam, mini-batches.

The experiment (collect, clone, evaluate on Figs. 6-8's scenarios, save) is
:mod:`sb3_uambrl.experiments.imitation_job`::

    python -m sb3_uambrl.experiments.imitation_job --env uambrl/Urban-v0 --episodes 20 --epochs 20 --out logs/il
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.utils import ConstantSchedule
from tqdm.auto import tqdm

from sb3_uambrl.baselines.pi_expert import PIExpert
from sb3_uambrl.models.ensemble_training import select_rows
from sb3_uambrl.uambrl.model_buffer import stack_observations
from sb3_uambrl.uambrl.policies import PaperCnnPolicy


@dataclass
class Demonstrations:
    """Observations (a dict of arrays for Dict spaces) and the expert's actions for them."""

    observations: Any
    actions: np.ndarray
    successes: list[bool]
    lengths: list[int]

    def __len__(self) -> int:
        return len(self.actions)


def collect_demonstrations(
    env_id: str = "uambrl/Urban-v0",
    episodes: int = 20,
    seed: int = 0,
    noise_std: float = 0.0,
    expert: PIExpert | None = None,
    progress_bar: bool = False,
) -> Demonstrations:
    """Drive ``episodes`` episodes with the expert and record (observation, expert action) pairs.

    :param env_id: scenario (the paper: scenario (a), ``uambrl/Urban-v0``)
    :param episodes: number of episodes; episode k is reset with seed ``seed + k``
    :param seed: first reset seed (pedestrians) and seed of the executed-action noise
    :param noise_std: std of the Gaussian noise on the *executed* steering (DART); labels stay clean
    :param expert: the demonstrator (default: :class:`PIExpert` with its defaults)
    :param progress_bar: show a progress bar over episodes
    """
    if episodes < 1 or noise_std < 0:
        raise ValueError(f"episodes must be >= 1 and noise_std >= 0, got {episodes}, {noise_std}")
    env = gym.make(env_id)
    expert = expert or PIExpert()
    rng = np.random.default_rng(seed)
    observations, actions, successes, lengths = [], [], [], []
    for episode in tqdm(range(episodes), desc="demonstrations", disable=not progress_bar):
        obs, _ = env.reset(seed=seed + episode)
        expert.reset()
        steps = 0
        while True:
            label = expert(env)
            observations.append(obs)
            actions.append(label)
            executed = np.clip(label + rng.normal(0.0, noise_std, label.shape), -1.0, 1.0) if noise_std else label
            obs, _, terminated, truncated, info = env.step(executed.astype(np.float32))
            steps += 1
            if terminated or truncated:
                break
        successes.append(bool(info["success"]))
        lengths.append(steps)
    env.close()
    return Demonstrations(stack_observations(observations), np.stack(actions).astype(np.float32), successes, lengths)


def behaviour_cloning(
    demonstrations: Demonstrations,
    observation_space: gym.Space,
    action_space: gym.Space,
    epochs: int = 20,
    batch_size: int = 64,
    learning_rate: float = 3e-4,
    seed: int = 0,
    policy_kwargs: dict | None = None,
    device: str = "cpu",
    progress_bar: bool = False,
) -> tuple[PaperCnnPolicy, list[float]]:
    """Fit the Table III actor to the demonstrations (MSE on the deterministic action).

    :param demonstrations: from :func:`collect_demonstrations`
    :param observation_space: the scenario's observation space
    :param action_space: its action space (steering, eq. 29)
    :param epochs: passes over the demonstrations
    :param batch_size: mini-batch size
    :param learning_rate: Adam learning rate
    :param seed: seed of the network initialisation and the batch order
    :param policy_kwargs: keyword arguments of :class:`PaperCnnPolicy`
    :param device: torch device
    :param progress_bar: show a progress bar over epochs
    :return: the policy (evaluation mode) and the mean training loss of every epoch
    """
    if epochs < 1 or batch_size < 1 or learning_rate <= 0:
        raise ValueError(f"epochs and batch_size must be >= 1 and learning_rate > 0, got {epochs}, {batch_size}, {learning_rate}")
    th.manual_seed(seed)
    rng = np.random.default_rng(seed)
    policy = PaperCnnPolicy(
        observation_space, cast(gym.spaces.Box, action_space), ConstantSchedule(learning_rate), **(policy_kwargs or {})
    ).to(device)
    optimizer = th.optim.Adam(policy.actor.parameters(), lr=learning_rate)
    targets = th.as_tensor(policy.scale_action(demonstrations.actions), device=device)  # [-1, 1]
    n = len(demonstrations)
    losses = []
    policy.set_training_mode(True)
    for _ in tqdm(range(epochs), desc="behaviour cloning", disable=not progress_bar):
        order, total = rng.permutation(n), 0.0
        for start in range(0, n, batch_size):
            rows = order[start : start + batch_size]
            obs = policy.obs_to_tensor(select_rows(demonstrations.observations, rows))[0]
            loss = th.nn.functional.mse_loss(policy.actor(obs, deterministic=True), targets[rows])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(rows)
        losses.append(total / n)
    policy.set_training_mode(False)
    return policy, losses


@th.no_grad()
def action_error(policy: PaperCnnPolicy, demonstrations: Demonstrations, batch_size: int = 256) -> float:
    """Mean squared error between the policy's deterministic actions and the expert's."""
    errors = []
    for start in range(0, len(demonstrations), batch_size):
        rows = slice(start, start + batch_size)
        actions = policy.actor(policy.obs_to_tensor(select_rows(demonstrations.observations, rows))[0], deterministic=True)
        errors.append(((actions.cpu().numpy() - policy.scale_action(demonstrations.actions[rows])) ** 2).sum())
    return float(np.sum(errors) / demonstrations.actions.size)
