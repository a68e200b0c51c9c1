"""Does σ² (eqs. 16-18) track the model's real error? Raw disagreement vs the calibrated σ² (not a test).

Trains UAMBRLSAC (``uncertainty="calibrated"``, the default) and, at several points of training,
measures the ensemble on real transitions it has never seen: the next ``--window`` transitions the
agent collects after a refit (they reach D_E only after the model is measured on them), and before
the first refit the untrained ensemble (normalisers fitted) on the first transitions of D_E. Per
point, for the raw disagreement σ² and the calibrated one (raw × the factor fitted at that refit on
D_E's holdout slots):

* calibration (magnitude): mean σ² / mean squared error of the ensemble mean, in the same units
  (data-std units; target [0.5, 2]);
* discrimination (ranking): Spearman correlation between σ² and the per-transition one-step error
  (the same for raw and calibrated: a global factor does not change a ranking), and between σ² at the
  start and the error after ``--k`` open-loop steps along the real actions (target ≥ 0.5), and between
  σ² summed over those steps (at the predicted states, as the per-step cut sees them) and that error;
  the k-step error in σ²'s units on every task, in the states' std on vector tasks only;
* the same magnitude and ranking where rollouts start: on D_E's continuing held-out rows, the factor
  fitted on one half of them (as a refit does on all) and measured on the other half;
* k* (eq. 18) at those states with the policy's action, raw and calibrated (Fig. 9's shape:
  ≤ 1 before the first refit, near ``k_base`` once the error is small).

A job of the one runner (:func:`~sb3_uambrl.experiments.driving_jobs.run_job`, tag ``calibration[-<tag>]``, no
evaluations): UAMBRLSAC with the task's YAML entry and :class:`CalibrationProbe` riding along; the result file, in
``benchmarks/results/uncertainty_calibration/``, keeps the probe's rows under ``"probe"``. Run from the repository
root with ``-m`` (the job names its probe ``benchmarks.uncertainty_calibration.CalibrationProbe``). The 0.1 script's
files (its own training loop, ``git show 03f518c:benchmarks/uncertainty_calibration.py``) are in
``benchmarks/results/archive/uncertainty_calibration/``.

    python -m benchmarks.uncertainty_calibration --task pendulum --steps 3000
    python -m benchmarks.uncertainty_calibration --task urban --steps 4400 --starts 1000 2000 3000 4000
    python -m benchmarks.uncertainty_calibration --task urban --steps 4400 --starts 1000 2000 3000 4000 \
        --params '{"model_kwargs": {"residual_image": true}}' --tag residual
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.experiments.driving_jobs import run_job
from sb3_uambrl.models.ensemble_training import TransitionData, select_rows
from sb3_uambrl.models.error_model import member_errors, members_prediction
from sb3_uambrl.uambrl.calibration import calibrate, sigma2_and_error
from sb3_uambrl.uambrl.horizon import adaptive_horizon, uncalibrated_sigma2
from sb3_uambrl.uambrl.multistep_error import RealRuns, open_loop_errors
from sb3_uambrl.uambrl.virtual_novelty import NOVELTY_INFO_KEY


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (ties broken by order; enough for continuous values); NaN where either
    side has a non-finite value."""
    if len(a) < 3 or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return float("nan")
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def shared_error_spearman(others_error: np.ndarray, member_error: np.ndarray) -> float:
    """Mean over members of the Spearman between the other members' error and the member's own, both
    ``(B, N)`` (:meth:`CalibrationProbe.member_errors`)."""
    return float(np.mean([spearman(others, own) for others, own in zip(others_error.T, member_error.T)]))


def stack(observations: list[Any]) -> Any:
    if isinstance(observations[0], dict):
        return {k: th.as_tensor(np.stack([o[k] for o in observations])) for k in observations[0]}
    return th.as_tensor(np.stack(observations))


class CalibrationProbe(BaseCallback):
    """Collects the real transitions after chosen refits and measures the then-current ensemble on them."""

    def __init__(self, starts: list[int], window: int, k: int, snapshots: str | None = None) -> None:
        super().__init__()
        self.starts, self.window, self.k = sorted(starts), window, k
        self.snapshots = None if snapshots is None else Path(snapshots)
        if self.snapshots is not None:
            self.snapshots.mkdir(parents=True, exist_ok=True)
        self._snapshot: dict | None = None
        self.rows: list[dict] = []
        self._pending: list[tuple] | None = None
        self._chunks: list[dict] = []
        self._episode = 0
        self._split: dict[str, float] = {}

    def result(self) -> dict[str, Any]:
        """What the job's result file keeps (``"probe"``): one row per measured point."""
        return {"rows": self.rows}

    def _on_training_start(self) -> None:
        model = self.model
        fit = model.fit_model

        def fit_and_probe() -> None:
            if model.model_fits == 0:
                self.measure_untrained()
            fit()

        model.fit_model = fit_and_probe

    def measure_untrained(self) -> None:
        """Before the first refit: the fresh ensemble, normalisers fitted, on D_E (never trained on)."""
        model = self.model
        data, slots = model.real_transitions()
        model.ensemble.fit_normalizers(*data)
        factor = calibrate(
            model.ensemble,
            data.select(th.as_tensor(np.flatnonzero(model._holdout_slots[slots]))),
            model.model_noise_std**2,
            error_model=model.error_model,
        ).factor
        episodes = np.cumsum(np.r_[0, model.replay_buffer.dones[: len(data) - 1, 0]]).astype(np.int64)
        self._split = self.measure_holdout_split()
        self.rows.append(self.summarize([self.measure(data, episodes, factor)], "before first refit"))

    @th.no_grad()
    def measure_holdout_split(self, max_rows: int = 2048) -> dict[str, float]:
        """Calibration where rollouts start: D_E's continuing holdout rows (never trained on) split in
        two, the factor fitted on one half as the refit fits it, σ² and error measured on the other."""
        model = self.model
        data, slots = model.real_transitions()
        rows = np.flatnonzero(model._holdout_slots[slots] & (data.terminals.cpu().numpy().reshape(-1) < 0.5))
        rows = rows[np.random.default_rng(0).permutation(len(rows))[:max_rows]]
        if len(rows) < 8:
            return {}
        fit_half, test_half = data.select(th.as_tensor(rows[0::2])), data.select(th.as_tensor(rows[1::2]))
        factor = calibrate(model.ensemble, fit_half, model.model_noise_std**2, error_model=model.error_model).factor
        raw, error = (
            values.numpy()
            for values in sigma2_and_error(model.ensemble, test_half, model.model_noise_std**2, error_model=model.error_model)
        )
        members = self.member_errors(model.ensemble(test_half.observations, test_half.actions), test_half)
        return {
            "holdout_n": len(error),
            "holdout_error": float(error.mean()),
            "ratio_calibrated_holdout": float(factor * raw.mean() / error.mean()),
            "spearman_1step_holdout": spearman(raw, error),
            "spearman_member_shared_holdout": shared_error_spearman(members["others_error"], members["member_error"]),
        }

    def _on_step(self) -> bool:
        model = self.model
        # a window opens right after a refit (the model is then fixed until the next one)
        if (
            self._pending is None
            and self.starts
            and model.model_fits > 0
            and self.num_timesteps >= self.starts[0]
            and model._steps_since_model_fit == 0
        ):
            self.starts.pop(0)
            self._pending, self._chunks = [], []
            self._split = self.measure_holdout_split()
            if self.snapshots is not None:
                self.open_snapshot()
        if self._pending is not None:
            info = self.locals["infos"][0]
            done = bool(self.locals["dones"][0])
            next_obs = info["terminal_observation"] if done else _first(self.locals["new_obs"])
            terminal = done and not info.get("TimeLimit.truncated", False)
            reward = float(self.locals["rewards"][0])
            if model.virtual_novelty() is not None:  # the model's target leaves NGU's term out (model_rewards)
                reward -= float(info.get(NOVELTY_INFO_KEY, 0.0))
            self._pending.append(
                (_first(model._last_obs), self.locals["buffer_actions"][0], next_obs, reward, float(terminal), self._episode)
            )
            collected = len(self._pending) + sum(len(c["raw"]) for c in self._chunks)
            refit_now = model._steps_since_model_fit + model.n_envs >= model.model_train_freq
            if collected >= self.window or refit_now:  # measure this chunk with the model that saw none of it
                self.measure_pending()
                if collected >= self.window:
                    self.rows.append(self.summarize(self._chunks, f"after refit {model.model_fits}"))
                    self._pending = None
        if self.locals["dones"][0]:
            self._episode += 1
        return True

    def measure_pending(self) -> None:
        obs, actions, next_obs, rewards, terminals, episodes = zip(*self._pending)
        data = TransitionData(
            stack(list(obs)),
            th.as_tensor(np.stack(actions)),
            stack(list(next_obs)),
            th.as_tensor(rewards, dtype=th.float32),
            th.as_tensor(terminals),
        )
        self._chunks.append(self.measure(data, np.array(episodes), self.model.uncertainty_calibration))
        self._pending = []
        if self._snapshot is not None:  # the first chunk: the transitions the snapshot's model never saw
            self._snapshot["next"] = data
            th.save(self._snapshot, self.snapshots / f"step{self._snapshot['step']}.pt")
            self._snapshot = None

    def open_snapshot(self) -> None:
        """What an offline study of σ² candidates needs at this point (``--snapshots``): the ensemble
        as it is now, D_E with its holdout slots and bootstrap counts; the next real transitions
        are added once measured (:meth:`measure_pending`)."""
        model = self.model
        data, slots = model.real_transitions()
        self._snapshot = {
            "step": self.num_timesteps,
            "fits": model.model_fits,
            "ensemble": copy.deepcopy(model.ensemble),
            "observation_space": model.observation_space,
            "d_e": data,
            "holdout": model._holdout_slots[slots].copy(),
            "counts": model._bootstrap_counts[slots].copy(),
            "member_variance": model.model_noise_std**2,
            "factor": model.uncertainty_calibration,
        }

    @th.no_grad()
    def measure(self, data: TransitionData, episodes: np.ndarray, factor: float) -> dict:
        """Per-transition raw σ², error, σ² at the policy's action and k-step pairs under the current model."""
        model = self.model
        ensemble = model.ensemble
        prediction = ensemble(data.observations, data.actions)
        raw = self.sigma2(prediction, data.observations, data.actions).numpy()
        error = ensemble.prediction_error(
            prediction, data.observations, data.next_observations, data.rewards, terminals=data.terminals
        ).numpy()
        policy_actions = model._rollout_action(data.observations)
        raw_policy = self.sigma2(ensemble(data.observations, policy_actions), data.observations, policy_actions).numpy()
        truncation = model._truncation
        step_sigma2 = (
            truncation.step_sigma2(
                ensemble, ensemble(data.observations, policy_actions), model.model_noise_std, data.observations, policy_actions
            )
            if truncation.reads_step_errors
            else None
        )
        k_agent = truncation.start_horizons(th.as_tensor(factor * raw_policy), step_sigma2)
        k_raw, k_accumulated, k_head, k_disagreement, k_error = self.kstep_errors(data, episodes, raw)
        return {
            "raw": raw,
            "error": error,
            "raw_policy": raw_policy,
            "factor": np.full(len(raw), factor),
            "k_agent": k_agent,
            "k_raw": k_raw,
            "k_accumulated": k_accumulated,
            "k_head": k_head,
            "k_disagreement": k_disagreement,
            "k_error": k_error,
            "k_error_model_units": self.kstep_model_errors(data, episodes),
            "terminal": data.terminals.numpy().astype(bool),
            **self.group_errors(prediction, data),
            **self.member_errors(prediction, data),
        }

    def sigma2(self, prediction, observations, actions: th.Tensor) -> th.Tensor:
        """The agent's uncalibrated σ²: eq. (16), or its error model's prediction (``uncertainty="error_model"``)."""
        model = self.model
        return uncalibrated_sigma2(model.ensemble, prediction, observations, actions, model.model_noise_std**2, model.error_model)

    def member_errors(self, prediction, data: TransitionData) -> dict[str, np.ndarray]:
        """Each member's own error and the error of the mean of the other N-1 members, per transition,
        ``(B, N)`` each: how much of one fit's error other fits of the same data share (a reference for
        the ranking; a σ² can only rank what is predictable without the true next state)."""
        ensemble, n = self.model.ensemble, prediction.normalized.shape[0]

        def error_of(members: list[int]) -> np.ndarray:
            return ensemble.prediction_error(
                members_prediction(prediction, members),
                data.observations,
                data.next_observations,
                data.rewards,
                terminals=data.terminals,
            ).numpy()

        others = np.stack([error_of([o for o in range(n) if o != m]) for m in range(n)], axis=1)
        return {"member_error": member_errors(ensemble, prediction, data).numpy(), "others_error": others}

    def group_errors(self, prediction, data: TransitionData) -> dict[str, np.ndarray]:
        """The image model's error per output group (image, physical, reward), per transition; the vector
        model's squared error and disagreement per output (state change dimensions, then the reward)."""
        ensemble = self.model.ensemble
        if not hasattr(ensemble, "group_names"):
            target = ensemble.target_normalizer.normalize(
                ensemble._targets(data.observations, data.next_observations, data.rewards)
            )
            error = (prediction.normalized.mean(dim=0) - target) ** 2
            spread = prediction.normalized.var(dim=0, unbiased=False)
            return {
                **{f"output_error_{i}": error[:, i].numpy() for i in range(error.shape[1])},
                **{f"output_disagreement_{i}": spread[:, i].numpy() for i in range(spread.shape[1])},
            }
        errors = ensemble.prediction_error(
            prediction, data.observations, data.next_observations, data.rewards, by_group=True, terminals=data.terminals
        )
        _, predicted_reward = ensemble.decode(data.observations, prediction.normalized.mean(dim=0))
        ended = confident = np.zeros(len(data), dtype=np.float32)
        if prediction.terminal_logits is not None:  # the chance that a rollout's step ends (drawn member, drawn end)
            ended = th.sigmoid(prediction.terminal_logits).mean(dim=0).numpy()
            confident = (prediction.terminal_logits > 0).float().mean(dim=0).numpy()  # members with p > 0.5
        if prediction.terminal_rewards is not None:  # what a virtual step costs where it ends
            terminal = data.terminals.numpy() > 0.5
            predicted_reward = np.where(terminal, prediction.terminal_rewards.mean(dim=0).numpy(), predicted_reward.numpy())
        return {
            **{f"error_{name}": values.numpy() for name, values in zip(ensemble.group_names(), errors)},
            "reward_true": data.rewards.numpy(),
            "reward_predicted": np.asarray(predicted_reward),
            "predicted_end": ended,
            "predicted_end_above_half": confident,
        }

    def summarize(self, chunks: list[dict], label: str) -> dict:
        model = self.model
        c = {key: np.concatenate([chunk[key] for chunk in chunks]) for key in chunks[0]}
        calibrated = c["factor"] * c["raw"]
        k = lambda s2: float(adaptive_horizon(s2, model.k_base, model.omega, model.k_max).mean())  # noqa: E731
        row = {
            "label": label,
            "step": self.num_timesteps,
            "fits": model.model_fits,
            "n": len(c["error"]),
            "error": float(c["error"].mean()),
            "raw_sigma2": float(c["raw"].mean()),
            "factor": float(c["factor"].mean()),
            "ratio_raw": float(c["raw"].mean() / c["error"].mean()),
            "ratio_calibrated": float(calibrated.mean() / c["error"].mean()),
            "spearman_1step": spearman(c["raw"], c["error"]),
            "spearman_kstep": spearman(c["k_raw"], c["k_error"]),
            "spearman_kstep_accumulated": spearman(c["k_accumulated"], c["k_error"]),
            # a k-step error model's own prediction of the k-step error at the start (uncertainty_kwargs['error_model'] horizon >= k)
            "spearman_kstep_head": spearman(c["k_head"], c["k_error"]),
            # the same three rankings against the k-step error in the units of σ² (what the head learns)
            "spearman_kstep_sigma_units": spearman(c["k_raw"], c["k_error_model_units"]),
            "spearman_kstep_accumulated_sigma_units": spearman(c["k_accumulated"], c["k_error_model_units"]),
            "spearman_kstep_head_sigma_units": spearman(c["k_head"], c["k_error_model_units"]),
            "spearman_kstep_disagreement_sigma_units": spearman(c["k_disagreement"], c["k_error_model_units"]),
            "kstep_error_sigma_units": float(c["k_error_model_units"].mean()) if len(c["k_error_model_units"]) else float("nan"),
            "k_star_raw": k(c["raw_policy"]),
            "k_star_calibrated": k(c["factor"] * c["raw_policy"]),
            "k_star_agent": float(c["k_agent"].mean()),  # the agent's own rule (eq. 18, or the k-step error model's)
            # terminal transitions (crashes) carry the reward's heavy tail: the error split by them
            "n_terminal": int(c["terminal"].sum()),
            "error_terminal": float(c["error"][c["terminal"]].mean()) if c["terminal"].any() else float("nan"),
            "error_nonterminal": float(c["error"][~c["terminal"]].mean()),
            "ratio_calibrated_nonterminal": float(calibrated[~c["terminal"]].mean() / c["error"][~c["terminal"]].mean()),
            # the ranking reference, per member and averaged: σ² vs the member's error, and the other
            # members' error vs it (the error that fits of the same data share; member_errors)
            "spearman_member_sigma2": float(np.mean([spearman(c["raw"], own) for own in c["member_error"].T])),
            "spearman_member_shared": shared_error_spearman(c["others_error"], c["member_error"]),
            **self._split,  # the same measures on D_E's held-out rows (measure_holdout_split)
        }
        if "reward_true" in c and c["terminal"].any():  # what a virtual crash costs against a real one
            row["terminal_reward_true"] = float(c["reward_true"][c["terminal"]].mean())
            row["terminal_reward_predicted"] = float(c["reward_predicted"][c["terminal"]].mean())
            row["nonterminal_reward_true"] = float(c["reward_true"][~c["terminal"]].mean())
            row["nonterminal_reward_predicted"] = float(c["reward_predicted"][~c["terminal"]].mean())
            row["terminal_predicted_end"] = float(c["predicted_end"][c["terminal"]].mean())  # crashes the model ends
            row["nonterminal_predicted_end"] = float(c["predicted_end"][~c["terminal"]].mean())
            row["terminal_predicted_end_above_half"] = float(c["predicted_end_above_half"][c["terminal"]].mean())
        for key in [key for key in c if key.startswith("output_")]:  # the vector model's outputs
            row[key] = float(c[key].mean())
        for key in [key for key in c if key.startswith("error_")]:  # the image model's groups
            row[key] = float(c[key].mean())
            row[f"{key}_nonterminal"] = float(c[key][~c["terminal"]].mean())
        print(" | ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        return row

    def kstep_starts(self, episodes: np.ndarray) -> np.ndarray:
        """Rows whose next ``k`` transitions lie in one episode (the starts of the k-step pairs)."""
        return np.array([t for t in range(len(episodes) - self.k) if episodes[t + self.k - 1] == episodes[t]], dtype=np.int64)

    @th.no_grad()
    def kstep_errors(
        self, data: TransitionData, episodes: np.ndarray, raw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """σ² at each start, σ² summed over the k open-loop steps of the ensemble mean along the real
        actions (at the predicted states: what the per-step cut sees), a k-step error model's predicted
        error of step k at the start (NaN without one), eq. (16)'s disagreement at the start (the
        default's signal, whatever the agent's σ²), and the error after those k steps in units of the
        states' std (vector states; NaN for Dict observations, whose images have no such unit)."""
        ensemble = self.model.ensemble
        starts = self.kstep_starts(episodes)
        if len(starts) == 0:
            return (np.zeros(0),) * 5
        obs = select_rows(data.observations, starts)
        head = np.full(len(starts), np.nan)
        disagreement = ensemble.uncertainty(ensemble(obs, data.actions[starts]), self.model.model_noise_std**2)  # eq. (16)
        error_model = self.model.error_model
        if error_model is not None and error_model.horizon >= self.k:
            head = error_model.step_sigma2(obs, data.actions[starts], disagreement)[:, self.k - 1].numpy()
        accumulated = th.zeros(len(starts))
        for step in range(self.k):
            actions = data.actions[starts + step]
            prediction = ensemble(obs, actions)
            accumulated += self.sigma2(prediction, obs, actions).cpu()
            obs, _ = ensemble.decode(obs, prediction.normalized.mean(dim=0))
        if isinstance(obs, dict):
            error = np.full(len(starts), np.nan)
        else:
            std = data.observations.float().std(dim=0).clamp_min(1e-6)
            error = (((obs - data.next_observations[starts + self.k - 1].float()) / std) ** 2).mean(dim=-1).numpy()
        return raw[starts], accumulated.numpy(), head, disagreement.cpu().numpy(), error

    @th.no_grad()
    def kstep_model_errors(self, data: TransitionData, episodes: np.ndarray) -> np.ndarray:
        """The error at step k of the same open-loop rollouts in the units of σ² (the model's
        ``prediction_error``: each group of the target, image included, in its std), which eq. (18) and a
        k-step error model read."""
        starts = self.kstep_starts(episodes)
        if len(starts) == 0:
            return np.zeros(0)
        steps = starts[:, None] + np.arange(self.k)
        runs = RealRuns(
            select_rows(data.observations, starts),
            data.actions[steps],
            select_rows(data.next_observations, steps),
            data.rewards[steps],
            data.terminals[steps],
            th.ones(steps.shape, dtype=th.bool),
        )
        return open_loop_errors(self.model.ensemble, runs)[:, -1].numpy()


def _first(batched: Any) -> Any:
    if isinstance(batched, dict):
        return {k: v[0] for k, v in batched.items()}
    return batched[0]


#: --task -> (env id, default measuring points)
TASKS = {"pendulum": ("Pendulum-v1", [150, 300, 600, 1200, 2400]), "urban": ("uambrl/Urban-v0", [1000, 2000, 3000, 4000, 5000])}
RESULTS = Path("benchmarks/results/uncertainty_calibration")


def run(
    task: str,
    steps: int,
    seed: int,
    starts: list[int] | None = None,
    window: int = 300,
    k: int = 5,
    params: dict | None = None,
    tag: str = "",
    snapshots: str | None = None,
    out: Path = RESULTS,
) -> Path:
    """One job of the runner: UAMBRLSAC with the task's YAML entry (``params`` over it), the probe riding along."""
    env_id, default_starts = TASKS[task]
    probe_kwargs = {"starts": list(starts or default_starts), "window": window, "k": k, "snapshots": snapshots}
    return run_job(
        "uambrl_sac",
        env_id,
        seed,
        steps,
        out,
        "-".join(["calibration", *([tag] if tag else [])]),
        params,
        eval_freq=0,
        final_episodes=0,
        checkpoint_freq=0,
        report=True,
        probe="benchmarks.uncertainty_calibration.CalibrationProbe",
        probe_kwargs=probe_kwargs,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=sorted(TASKS), default="pendulum")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--starts", type=int, nargs="+", default=None, help="env steps after which to measure")
    parser.add_argument("--window", type=int, default=300, help="real transitions per measurement")
    parser.add_argument("--k", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--params", type=json.loads, default=None, help="UAMBRLSAC arguments over the task's (JSON)")
    parser.add_argument("--tag", default="", help="names a --params variant (part of the job's tag)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--snapshots",
        default=None,
        help="a folder to save, at each point after a refit, the ensemble, D_E and the next transitions (torch.save)",
    )
    args = parser.parse_args()
    if args.params and not args.tag:
        parser.error("--params needs a --tag that names the variant")
    out = run(args.task, args.steps, args.seed, args.starts, args.window, args.k, args.params, args.tag, args.snapshots, args.out)
    print_tables(json.loads(out.read_text())["probe"]["rows"], args.task, args.k)
    print(f"wrote {out}")


def print_tables(rows: list[dict], task: str, k: int) -> None:
    """The two tables of a job's probe rows."""
    print(
        f"\n| {task} | step | fits | error | raw σ² | factor | σ²/error raw | σ²/error calibrated | Spearman 1-step | Spearman {k}-step | Spearman {k}-step, summed σ² | Spearman {k}-step, k-step head | k* raw | k* calibrated | k* agent "  # noqa: E501 (a table row)
        "| D_E holdout: error | σ²/error calibrated | Spearman 1-step | per member: Spearman σ² | shared error (holdout) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['label']} | {r['step']} | {r['fits']} | {r['error']:.3f} | {r['raw_sigma2']:.4f} | {r['factor']:.1f} "
            f"| {r['ratio_raw']:.3f} | {r['ratio_calibrated']:.2f} | {r['spearman_1step']:.2f} | {r['spearman_kstep']:.2f} | {r['spearman_kstep_accumulated']:.2f} "  # noqa: E501 (a table row)
            f"| {r.get('spearman_kstep_head', float('nan')):.2f} | {r['k_star_raw']:.2f} | {r['k_star_calibrated']:.2f} | {r.get('k_star_agent', float('nan')):.2f} | {r.get('holdout_error', float('nan')):.3f} "  # noqa: E501 (a table row)
            f"| {r.get('ratio_calibrated_holdout', float('nan')):.2f} | {r.get('spearman_1step_holdout', float('nan')):.2f} "
            f"| {r['spearman_member_sigma2']:.2f} | {r['spearman_member_shared']:.2f} "
            f"({r.get('spearman_member_shared_holdout', float('nan')):.2f}) |"
        )
    print(
        f"\n| {task}: {k}-step error in the units of σ² | step | mean error | Spearman, σ² at the start | summed σ² | k-step head "
        "| eq. (16) disagreement at the start |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['label']} | {r['step']} | {r.get('kstep_error_sigma_units', float('nan')):.4f} "
            f"| {r.get('spearman_kstep_sigma_units', float('nan')):.2f} | {r.get('spearman_kstep_accumulated_sigma_units', float('nan')):.2f} "
            f"| {r.get('spearman_kstep_head_sigma_units', float('nan')):.2f} "
            f"| {r.get('spearman_kstep_disagreement_sigma_units', float('nan')):.2f} |"
        )


if __name__ == "__main__":
    main()
