"""The exact-model ceiling of the driving comparison: UA-MBRL's loop with the simulator as its model.

:class:`ExactModelUAMBRLSAC` is :class:`~sb3_uambrl.UAMBRLSAC` with the learned ensemble replaced by
the simulator itself. highway-env scenarios deep-copy cleanly (its tree-search agents rely on it),
but D_E holds observations, not simulator states, so the agent keeps **snapshots**: a copy of the
training env taken after every real step, at the state whose observation the policy acts on next.
The snapshots are a reservoir sample (Vitter's algorithm R) of all real states so far, so sampling
rollout starts from them is uniform over the agent's history, like sampling starts from D_E
(Table I line 8), at bounded memory (``snapshot_capacity`` copies of ~25 KB each).

A rollout copies a snapshot and steps the copy with the stochastic policy (Table I line 11). The
ensemble has sigma^2 = 0 everywhere, so eq. (18) gives k* = k_base and nothing is cut by uncertainty;
a rollout also ends at a real termination (stored with ``done = 1``) or time limit (``done = 0``).

What is copied and what is not: the env below the NGU novelty wrapper (scenario, objective eq. (24)
and potential shaping eq. (25), all deterministic given the state and the action) is copied; the
novelty term of eq. (26) comes from the live :class:`~sb3_uambrl.wrappers.NGUReward` without
updating it (its networks, memory and normaliser take ~40 MB, and they are what the real env would
use at this moment). So a virtual transition is exactly the transition the real env would produce
from that state with that action, reward included.

``frozen_image=True`` is the ablation that asks what the learned image model's error costs: every
virtual observation keeps the rollout's start frame while the physical state, reward and termination
stay the simulator's (the image model's held-out pixel error is about that of predicting no change:
docs/driving_efficiency.md, "What the image model's frames cost"). The policy acts on, and D_M stores, the frozen frames, and the
novelty term reads them, as it reads the learned model's predicted frames.

``virtual_image="ego_motion"`` asks the same of UA-MBRL's ego-motion frames
(:mod:`sb3_uambrl.envs.ego_motion_frames`): every virtual frame is the rollout's start frame seen from
the step's next pose (the simulator's, or the learned one with ``learned_parts=("physical",)``), a
static world at the target speed; termination and reward stay the simulator's unless learned (a learned
``"crash"`` is then the ``termination_fn`` on the moved frame, as in UA-MBRL's rollouts). So it
measures what the static-world frames cost, apart from the learned pose, reward and crash rule.

``learned_parts`` is the part-swap ablation that names which part of the learned model costs what: the
agent fits its ensemble as :class:`~sb3_uambrl.UAMBRLSAC` does, and each named part of a virtual step
comes from the ensemble's one-step prediction (:func:`~sb3_uambrl.uambrl.rollouts.sample_step`, from
the stored observation and the same action) instead of the simulator:

- ``"image"`` / ``"physical"``: that key of the next observation;
- ``"crash"``: whether the step ends as UA-MBRL decides it (the ``termination_fn`` on the stored virtual
  frame, as the driving YAML sets it: the predicted frame, or with ``virtual_image="ego_motion"`` the moved
  start frame; else the learned head). Where the simulator's copy ends and the learned rule does not,
  the rollout stops there anyway (a crashed copy cannot go on), stored with the learned flag;
- ``"reward"``: the step's reward, the model's terminal reward where the step ends, else its continuing one
  (both below the novelty term, which is added from the live wrapper as above).

The rest stays exact, the horizon is k_base (sigma^2 = 0), and a non-finite learned prediction ends its
rollout unstored. Each learned part is predicted from the stored observation, which holds the learned
parts of the step before, as in :class:`~sb3_uambrl.UAMBRLSAC`'s own rollouts: all four learned is the
learned model's rollouts at the fixed horizon k_base (no uncertainty cut), except that a rollout also
stops where the simulator's copy ends.

The driving job runner gives the ceiling the simulator's frames (``virtual_image="predicted"``) and an
ensemble with a residual decoder whatever the driving YAML sets for UA-MBRL (its ego-motion frames and no
decoder): ``driving_jobs.ALGORITHM_DEFAULTS``, the settings of the ceiling's committed runs. On a vector task
(Pendulum-v1 in ``benchmarks/sample_efficiency.py``, any env that deep-copies) it runs the task's YAML entry as it is.

This is a benchmark instrument, the one exact-model mechanism of the project (the ceiling of what virtual data can
add at the same number of SAC updates, on the driving scenarios and on vector tasks alike), not an algorithm: it
needs the simulator, which a real car does not have.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnvWrapper, VecMonitor, VecNormalize

from sb3_uambrl.models.ensemble_training import select_rows
from sb3_uambrl.uambrl import UAMBRLSAC
from sb3_uambrl.uambrl.model_buffer import stack_observations
from sb3_uambrl.uambrl.rollouts import FrameRule, HeldFrames, SampledStep, sample_step
from sb3_uambrl.uambrl.virtual_novelty import find_novelty_wrapper
from sb3_uambrl.wrappers import NGUReward

#: the parts of a virtual step that ``learned_parts`` can take from the learned model
LEARNED_PARTS = ("image", "physical", "crash", "reward")


def _below_novelty(env: gym.Env) -> tuple[gym.Env, NGUReward | None]:
    """The part of a wrapper chain that is copied, and the NGU wrapper above it (if any)."""
    novelty = find_novelty_wrapper(env)
    return (env, None) if novelty is None else (novelty.env, novelty)


def _check_learned_parts(parts: Sequence[str], frozen_image: bool, moved_image: bool) -> tuple[str, ...]:
    if isinstance(parts, str):
        parts = (parts,)
    parts = tuple(parts)
    unknown = [part for part in parts if part not in LEARNED_PARTS]
    if unknown or len(set(parts)) != len(parts):
        raise ValueError(f"learned_parts must be distinct names among {LEARNED_PARTS}, got {parts!r}")
    if frozen_image and "image" in parts:
        raise ValueError("frozen_image and a learned 'image' part both set the virtual frame: choose one")
    if moved_image and (frozen_image or "image" in parts):
        raise ValueError(
            "virtual_image='ego_motion' sets the virtual frame from the step's pose: frozen_image and a learned "
            f"'image' would set it too; got frozen_image={frozen_image}, learned_parts={parts!r}"
        )
    return parts


class SimulatorSnapshots:
    """A reservoir sample of deep copies of an env, uniform over every state offered so far, or
    (``recent=True``) the last ``capacity`` states offered.

    :param capacity: number of copies kept (>= 1)
    :param seed: seed of the reservoir's and the sampler's generator
    :param recent: keep the newest ``capacity`` states (a ring, one copy per offer) instead of a reservoir
    """

    def __init__(self, capacity: int, seed: int | None = None, recent: bool = False) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)) or capacity < 1:
            raise ValueError(f"snapshot capacity must be an integer >= 1, got {capacity!r}")
        self.capacity = int(capacity)
        self.recent = bool(recent)
        self.snapshots: list[tuple[gym.Env, Any]] = []
        self.seen = 0
        self._rng = np.random.default_rng(seed)

    def offer(self, env: gym.Env, observation: Any) -> None:
        """Keep a copy of ``env`` and its current ``observation``: always, over the oldest (``recent``),
        or with probability capacity / states seen (algorithm R)."""
        self.seen += 1
        if len(self.snapshots) < self.capacity:
            self.snapshots.append(copy.deepcopy((env, observation)))
            return
        if self.recent:
            self.snapshots[(self.seen - 1) % self.capacity] = copy.deepcopy((env, observation))
            return
        slot = int(self._rng.integers(self.seen))
        if slot < self.capacity:  # copy only when kept
            self.snapshots[slot] = copy.deepcopy((env, observation))

    def sample(self, n: int) -> list[tuple[gym.Env, Any]]:
        """``n`` fresh copies of uniformly drawn (env, observation) snapshots (the kept ones stay untouched)."""
        if not self.snapshots:
            raise RuntimeError("no snapshot yet: offer() a state first")
        picks = self._rng.integers(len(self.snapshots), size=n)
        return [copy.deepcopy(self.snapshots[i]) for i in picks]


class ExactModelUAMBRLSAC(UAMBRLSAC):
    """UAMBRLSAC whose virtual transitions come from copies of the simulator (see the module docstring).

    Takes every argument of :class:`~sb3_uambrl.UAMBRLSAC` (the ensemble arguments are accepted and
    unused) and:

    :param snapshot_capacity: simulator copies kept as rollout starts (a reservoir over all real
        states; 2000 copies take ~50 MB on the driving scenarios); with ``rollout_start_window`` N the
        snapshots are the last N real states instead
    :param frozen_image: keep every virtual observation's ``"image"`` at the rollout's start frame
        (the physical state, reward and termination stay exact): what virtual data is worth when the
        frames predict no change (``virtual_image="held"``, UA-MBRL's own option, sets it too)
    :param learned_parts: the parts of a virtual step taken from the fitted ensemble (module docstring):
        any of ``"image"``, ``"physical"``, ``"crash"``, ``"reward"``

    ``virtual_image="ego_motion"`` moves the start frame by each step's pose (module docstring); it
    excludes ``frozen_image`` and a learned ``"image"``; a learned ``"crash"`` then reads the moved frame.
    """

    def __init__(
        self,
        *args: Any,
        snapshot_capacity: int = 2000,
        frozen_image: bool = False,
        learned_parts: Sequence[str] = (),
        **kwargs: Any,
    ) -> None:
        self.snapshot_capacity = snapshot_capacity
        self.frozen_image = bool(frozen_image) or kwargs.get("virtual_image") == "held"  # the same idea, the simulator's way
        self.learned_parts = _check_learned_parts(learned_parts, self.frozen_image, kwargs.get("virtual_image") == "ego_motion")
        super().__init__(*args, **kwargs)
        if self.env is not None:
            if self.n_envs != 1:
                raise ValueError(f"ExactModelUAMBRLSAC snapshots one env; got n_envs = {self.n_envs}")
            wrapper = self.env
            while isinstance(wrapper, VecEnvWrapper):  # snapshots hold raw env observations
                if not isinstance(wrapper, (VecNormalize, VecMonitor)):
                    raise ValueError(
                        f"ExactModelUAMBRLSAC cannot snapshot through {type(wrapper).__name__}: "
                        "the copies' observations would not be the buffer's"
                    )
                wrapper = wrapper.venv
        if self.frozen_image and not (
            isinstance(self.observation_space, gym.spaces.Dict) and "image" in self.observation_space.spaces
        ):
            raise ValueError(
                f"frozen_image needs a Dict observation with an 'image' key (the driving envs'), got {self.observation_space}"
            )
        keys = [part for part in self.learned_parts if part in ("image", "physical")]
        if keys and not (isinstance(self.observation_space, gym.spaces.Dict) and set(keys) <= set(self.observation_space.spaces)):
            raise ValueError(
                f"learned_parts {keys} need a Dict observation with those keys (the driving envs'), got {self.observation_space}"
            )

    @property
    def virtual_frames(self) -> FrameRule | None:
        """Frozen frames are held frames: the learned parts' k-step measurements roll out as the rollouts store."""
        return HeldFrames() if self.frozen_image else super().virtual_frames

    def _setup_model(self) -> None:
        super()._setup_model()
        # rollout_start_window: the last N real states, as UAMBRLSAC draws its starts from D_E's last N rows
        window = self.rollout_start_window
        self.snapshots = SimulatorSnapshots(
            window or self.snapshot_capacity, seed=self.seed, recent=window is not None
        )  # rebuilt empty on load

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "snapshots"]

    def _live_env(self) -> gym.Env:
        env = cast(Any, self.env).envs[0]  # DummyVecEnv of one env
        return env.env if isinstance(env, Monitor) else env

    def take_snapshot(self) -> None:
        """Offer the live env and the observation the policy acts on next (after SB3's reset at an
        episode end) to the reservoir."""
        observation = select_rows(self.raw_last_observation(), 0)  # the one env's raw observation
        self.snapshots.offer(_below_novelty(self._live_env())[0], observation)

    def _on_step(self) -> None:
        self.take_snapshot()  # before any injection, so the newest state can start a rollout
        super()._on_step()

    def fit_model(self) -> None:
        """Nothing to fit, the simulator being exact, unless parts are taken from the learned model."""
        if self.learned_parts:
            super().fit_model()
        else:
            self._model_fitted, self._steps_since_model_fit = True, 0

    def _learned_step(self, observations: Any, actions: th.Tensor) -> SampledStep:
        """The fitted ensemble's one-step prediction of every row (Table I line 11's member draw); with ego-motion
        frames the ``termination_fn`` reads the moved frame later (:meth:`_learned_end`), not the decoder's here."""
        prediction = self.ensemble(observations, actions)
        on_decoded = None if self.virtual_image == "ego_motion" else self.termination_fn
        return sample_step(
            self.ensemble, prediction, observations, actions, self.model_noise_std, self._observation_bounds, on_decoded
        )

    def _swap_observation(self, next_obs: dict, learned: SampledStep, row: int) -> dict:
        """The exact next observation with its learned keys replaced by ``learned``'s ``row``."""
        for key in ("image", "physical"):
            if key in self.learned_parts:
                next_obs = {
                    **next_obs,
                    key: cast(dict, learned.next_observations)[key][row].cpu().numpy().astype(next_obs[key].dtype),
                }
        return next_obs

    def _learned_end(self, obs: dict, action: np.ndarray, next_obs: dict, learned: SampledStep, row: int) -> bool:
        """UA-MBRL's termination of the step: the rule on the stored ego-motion frame, else ``learned``'s flag."""
        if self.virtual_image == "ego_motion" and self.termination_fn is not None:
            (obs_tensor, _), (next_tensor, _) = self.policy.obs_to_tensor(obs), self.policy.obs_to_tensor(next_obs)
            return bool(self.termination_fn(obs_tensor, th.as_tensor(action, device=self.device)[None], next_tensor)[0])
        return bool(learned.dones[row])

    def _swap_outcome(
        self, obs: dict, action: np.ndarray, next_obs: dict, reward: float, terminated: bool, learned: SampledStep, row: int
    ) -> tuple[float, bool]:
        """The exact step's reward and end with ``learned_parts`` ("crash", "reward") taken from ``learned``'s ``row``."""
        done = self._learned_end(obs, action, next_obs, learned, row) if "crash" in self.learned_parts else bool(terminated)
        if "reward" in self.learned_parts:
            ends_learned = done and learned.terminal_rewards is not None
            reward = float(cast(th.Tensor, learned.terminal_rewards if ends_learned else learned.rewards)[row])
        return reward, done

    def _moved_frame(self, start: dict, current: dict, next_obs: dict, steps: int) -> dict:
        """``next_obs`` with its image the start frame seen from its pose (the env's ego-motion rule)."""
        rule = self.ego_motion_frames
        start, current, following = (cast(dict, self.policy.obs_to_tensor(obs)[0]) for obs in (start, current, next_obs))
        moved = rule(None, start, current, following, steps)[rule.image_key][0]
        return {**next_obs, rule.image_key: moved.cpu().numpy().astype(next_obs[rule.image_key].dtype)}

    def simulate(self, starts: list[tuple[gym.Env, Any]], horizons: np.ndarray) -> dict[str, Any]:
        """Step each (env copy, its observation) in ``starts`` for up to its horizon with the stochastic policy.

        :return: the transitions (obs, actions in [-1, 1], next obs, rewards, dones) and the
            stored length of each rollout
        """
        novelty = _below_novelty(self._live_env())[1]
        envs, observations = [env for env, _ in starts], [obs for _, obs in starts]
        start_observations = list(observations)
        active = list(range(len(starts)))
        lengths = np.zeros(len(starts), dtype=np.int64)
        rows: dict[str, list] = {"obs": [], "actions": [], "next_obs": [], "rewards": [], "dones": []}
        for step in range(int(horizons.max(initial=0))):
            active = [i for i in active if step < horizons[i]]
            if not active:
                break
            obs_batch = stack_observations([observations[i] for i in active])
            with th.no_grad():
                tensor, _ = self.policy.obs_to_tensor(obs_batch)
                action_tensor = self._rollout_action(tensor)
                learned = self._learned_step(tensor, action_tensor) if self.learned_parts else None
            actions = action_tensor.cpu().numpy()  # [-1, 1], as D_E stores them
            still: list[int] = []
            for row, (i, action) in enumerate(zip(active, actions)):
                next_obs, reward, terminated, truncated, _ = envs[i].step(self.policy.unscale_action(action))
                ends = terminated
                if self.frozen_image:  # the frame predicts no change; the rest stays exact
                    next_obs = {**next_obs, "image": observations[i]["image"]}
                if learned is not None:
                    if not bool(learned.finite[row]):  # a non-finite prediction never enters D_M
                        self.counts["nonfinite_dropped"] += 1
                        continue
                    next_obs = self._swap_observation(next_obs, learned, row)
                if self.virtual_image == "ego_motion":  # the start frame seen from this step's pose
                    next_obs = self._moved_frame(start_observations[i], observations[i], next_obs, step + 1)
                if learned is not None:
                    reward, ends = self._swap_outcome(observations[i], action, next_obs, float(reward), terminated, learned, row)
                if novelty is not None:  # eq. (26) from the live wrapper, no update
                    reward = float(reward) + novelty.weight * novelty.bonus(novelty.novelty(next_obs))
                rows["obs"].append(observations[i])
                rows["actions"].append(action)
                rows["next_obs"].append(next_obs)
                rows["rewards"].append(float(reward))
                rows["dones"].append(float(ends))
                lengths[i] += 1
                observations[i] = next_obs
                if not (ends or terminated or truncated):
                    still.append(i)
            active = still
        if not rows["rewards"]:  # every prediction was non-finite
            return {
                "obs": None,
                "actions": np.zeros((0, *cast("tuple[int, ...]", self.action_space.shape)), dtype=np.float32),
                "next_obs": None,
                "rewards": np.zeros(0, dtype=np.float32),
                "dones": np.zeros(0, dtype=np.float32),
                "lengths": lengths,
            }
        return {
            "obs": stack_observations(rows["obs"]),
            "actions": np.stack(rows["actions"]),
            "next_obs": stack_observations(rows["next_obs"]),
            "rewards": np.asarray(rows["rewards"], dtype=np.float32),
            "dones": np.asarray(rows["dones"], dtype=np.float32),
            "lengths": lengths,
        }

    def inject_rollouts(self) -> None:
        """Table I lines 7-12 with the simulator as the model: sigma^2 = 0, so k* = k_base (eq. 18)."""
        started = time.perf_counter()
        self._steps_since_rollouts = 0
        self.policy.set_training_mode(False)
        horizons = self._truncation.start_horizons(th.zeros(self.n_rollouts))
        virtual = self.simulate(self.snapshots.sample(self.n_rollouts), horizons)
        if len(virtual["rewards"]):
            self.model_buffer.extend(
                virtual["obs"], virtual["next_obs"], virtual["actions"], virtual["rewards"], virtual["dones"]
            )
        self.counts["virtual_transitions"] += len(virtual["rewards"])
        self.counts["rollouts"] += self.n_rollouts
        self.counts["terminal"] += int(virtual["dones"].sum())
        self.time_spent["rollouts"] += time.perf_counter() - started
        self.last_rollouts = {
            "k_star": horizons,
            "start_sigma2": np.zeros(self.n_rollouts),
            "lengths": virtual["lengths"],
            "cut_by_uncertainty": 0,
            "terminal": int(virtual["dones"].sum()),
        }
        self.logger.record("uambrl/rollout_length_mean", float(virtual["lengths"].mean()))
        for name, value in self.counts.items():
            self.logger.record(f"uambrl/{name}", value)
