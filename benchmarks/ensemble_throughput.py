"""Throughput of the batched ensembles against a Python loop over separate members (not a test).

For the vector (MLP) ensemble, the paper's image + physical ensemble (Table I) and the same design on
an Atari-style 4-frame 84x84 stack and a 96x96 RGB image, in one process:
training steps/s at batch 128 per member (forward + backward of all 5 members) and rollout states/s
(one prediction step of all members for a batch of states), batched vs looped; then env steps/s of
SAC and of UAMBRLSAC on ``uambrl/Urban-v0`` per CPU second (their shipped YAML entries with a small buffer and few
refit steps, as jobs of the one runner), and the memory per virtual transition. One measurement job
(:mod:`sb3_uambrl.experiments.measurement_jobs`): ``benchmarks/results/ensemble_throughput/ensemble_throughput-<tag>_s0.json``
(tag: ``threads<N>`` unless given), the env-steps jobs' own files in its ``jobs/`` folder.

    python benchmarks/ensemble_throughput.py                 # CPU, and CUDA where available
    python benchmarks/ensemble_throughput.py --env-steps 0   # ensembles only
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.experiments.driving_jobs import run_job
from sb3_uambrl.experiments.measurement_jobs import run_measurement
from sb3_uambrl.models import VectorEnsembleModel
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel

ENSEMBLE_SIZE = 5


def seconds_per_call(function, min_seconds: float = 0.5, min_calls: int = 2) -> float:
    if th.cuda.is_available():
        th.cuda.synchronize()
    calls, started = 0, time.perf_counter()
    while calls < min_calls or time.perf_counter() - started < min_seconds:
        function()
        calls += 1
    if th.cuda.is_available():
        th.cuda.synchronize()
    return (time.perf_counter() - started) / calls


def best_seconds_per_call(batched, looped, rounds: int = 3, min_seconds: float = 0.5) -> tuple[float, float]:
    """Seconds per call of both, measured in alternating rounds after a warm-up of each; the best
    round of each counts (one-off costs such as first allocations and a busy neighbour fall out)."""
    batched(), looped()
    times = [(seconds_per_call(batched, min_seconds), seconds_per_call(looped, min_seconds)) for _ in range(rounds)]
    return min(t[0] for t in times), min(t[1] for t in times)


def timed_calls(model, members, inputs, member_loss, member_predict, batch: int, device: str, ensemble_predict=None):
    """The four workloads: batched/looped training step, batched/looped prediction of ``n`` states.

    ``ensemble_predict(obs, act)`` is the batched counterpart of ``member_predict`` (default: the
    model's forward): both sides compute the same member outputs."""
    ensemble_predict = ensemble_predict or model

    def batched_train():
        obs, act = inputs((ENSEMBLE_SIZE, batch))
        zeros = th.zeros(ENSEMBLE_SIZE, batch, device=device)
        loss, _ = model.loss(obs, act, obs, zeros, zeros)
        loss.sum().backward()

    def looped_train():
        total = 0.0
        for member in members:
            obs, act = inputs((batch,))
            total = total + member_loss(member, obs, act)
        total.backward()

    def batched_predict(n):
        obs, act = inputs((n,))
        return lambda: ensemble_predict(obs, act)

    def looped_predict(n):
        obs, act = inputs((n,))
        return lambda: [member_predict(member, obs, act) for member in members]

    return batched_train, looped_train, batched_predict, looped_predict


def vector_case(device: str, batch: int):
    observation_space, action_space = spaces.Box(-np.inf, np.inf, (17,)), spaces.Box(-1, 1, (6,))
    model = VectorEnsembleModel(observation_space, action_space, ENSEMBLE_SIZE).to(device)
    members = [model.network.member(n).to(device) for n in range(ENSEMBLE_SIZE)]

    def inputs(lead):
        return th.randn(*lead, 17, device=device), th.randn(*lead, 6, device=device)

    def predict(member, obs, act):
        return member(model._inputs(obs, act))

    return timed_calls(model, members, inputs, lambda m, o, a: (predict(m, o, a) ** 2).mean(), predict, batch, device)


def image_case(device: str, batch: int, channels_last_members: bool = False, shape: tuple = (1, 64, 64), frame_stack: int = 1):
    """``channels_last_members``: the loop's members (and their inputs) in the batched model's
    memory layout, which separates the gain of batching from that of the layout. ``shape`` other
    than the paper's (1, 64, 64): an image Box alone (no physical state), ``frame_stack`` frames."""
    paper = shape == (1, 64, 64)
    image_space = spaces.Box(0, 255, shape, np.uint8)
    space = (
        spaces.Dict({"image": image_space, "physical": spaces.Box(-np.inf, np.inf, (3,), np.float32)}) if paper else image_space
    )
    model = ImageEnsembleModel(space, spaces.Box(-1.0, 1.0, (1,), np.float32), ENSEMBLE_SIZE, frame_stack=frame_stack).to(device)
    layout = th.channels_last if channels_last_members else th.contiguous_format
    members = [model.member(n).to(memory_format=layout) for n in range(ENSEMBLE_SIZE)]

    def inputs(lead):
        image = th.randint(0, 256, (*lead, *shape), device=device, dtype=th.uint8).float()
        if len(lead) == 1:
            image = image.contiguous(memory_format=layout)
        physical = th.randn(*lead, 3, device=device)
        return ({"image": image, "physical": physical} if paper else image), th.rand(*lead, 1, device=device) * 2 - 1

    def predict(member, obs, act):
        image = obs["image"] if paper else obs
        physical = obs["physical"] if paper else th.zeros(*image.shape[:-3], 1, device=device)
        return member([image / 255.0], physical, act)

    def loss(member, obs, act):
        (image_logits,), physical, reward, *_ = predict(member, obs, act)
        image = obs["image"] if paper else obs
        target = image[..., image.shape[-3] - image_logits.shape[-3] :, :, :] / 255.0
        return ((th.sigmoid(image_logits) - target) ** 2).mean() + (physical**2).mean() + (reward**2).mean()

    # both sides: every member's raw outputs (the model's forward also builds eq. 16's normalised vector)
    return timed_calls(model, members, inputs, loss, predict, batch, device, ensemble_predict=model._raw_outputs)


CASES = {
    "vector MLP (17-d state)": vector_case,
    "image+physical (Table I)": image_case,
    "image+physical, loop of channels-last members": lambda device, batch: image_case(device, batch, channels_last_members=True),
    "image (4, 84, 84), 4-frame stack": lambda device, batch: image_case(device, batch, shape=(4, 84, 84), frame_stack=4),
    "image (3, 96, 96)": lambda device, batch: image_case(device, batch, shape=(3, 96, 96)),
}


def ensemble_rows(
    device: str, batch: int, rollout_batches: list[int], rounds: int = 3, min_seconds: float = 0.5
) -> list[dict[str, Any]]:
    """Per ensemble: training steps/s and rollout states/s, batched and looped (the best of ``rounds`` rounds of at
    least ``min_seconds`` each)."""
    rows = []
    for name, case in CASES.items():
        batched_train, looped_train, batched_predict, looped_predict = case(device, batch)
        b, lo = (1 / seconds for seconds in best_seconds_per_call(batched_train, looped_train, rounds, min_seconds))
        rows.append(
            {
                "device": device,
                "ensemble": name,
                "measure": f"training steps/s (batch {batch} per member)",
                "batched": b,
                "loop": lo,
            }
        )
        with th.no_grad():
            for n in rollout_batches:
                b, lo = (
                    n / seconds for seconds in best_seconds_per_call(batched_predict(n), looped_predict(n), rounds, min_seconds)
                )
                rows.append(
                    {"device": device, "ensemble": name, "measure": f"rollout states/s (batch {n})", "batched": b, "loop": lo}
                )
    return rows


#: the env-steps jobs' settings over the shipped YAML entries (a small buffer, few refit steps)
DRIVING = {"buffer_size": 20_000, "learning_starts": 100}
UAMBRL_DRIVING = {
    "model_train_freq": 250,
    "model_fit_kwargs": {"max_gradient_steps": 10},
    "n_rollouts": 32,
    "rollout_freq": 20,
    "model_buffer_size": 20_000,
}


def env_step_rows(steps: int, device: str, out: Path) -> list[dict[str, Any]]:
    """Env steps per CPU second of SAC and UAMBRLSAC on ``uambrl/Urban-v0``: jobs of the one runner (no evaluations)."""
    rows = []
    for algo, overrides in (("sac", DRIVING), ("uambrl_sac", {**DRIVING, **UAMBRL_DRIVING})):
        path = run_job(
            algo,
            "uambrl/Urban-v0",
            0,
            steps,
            out,
            f"throughput-{device}",
            overrides,
            eval_freq=0,
            final_episodes=0,
            device=device,
            checkpoint_freq=0,
        )
        result = json.loads(path.read_text())
        rows.append(
            {
                "device": device,
                "algorithm": algo,
                "env_steps_per_cpu_s": steps / result["cpu_s"]["train_total"],
                "result_file": path.name,
            }
        )
    return rows


def virtual_transition_bytes() -> float:
    """Memory per virtual transition in D_M on the driving envs (uint8 images, Dict observation)."""
    model = UAMBRLSAC("CnnPolicy", gym.make("uambrl/Urban-v0"), buffer_size=10, model_buffer_size=100, device="cpu")
    buffer = model.model_buffer
    arrays = [
        *buffer.observations.values(),
        *buffer.next_observations.values(),
        buffer.actions,
        buffer.rewards,
        buffer.dones,
        buffer.timeouts,
    ]
    return sum(a.nbytes for a in arrays) / buffer.buffer_size


def throughput(
    seed: int,
    batch: int,
    rollout_batches: list[int],
    env_steps: int,
    devices: list[str],
    jobs: str,
    rounds: int = 3,
    min_seconds: float = 0.5,
) -> dict[str, Any]:
    """The measurement job: the ensembles on every device, then the env-steps jobs (``jobs``: their folder)."""
    th.manual_seed(seed)
    rows = [row for device in devices for row in ensemble_rows(device, batch, rollout_batches, rounds, min_seconds)]
    steps = [row for device in devices for row in env_step_rows(env_steps, device, Path(jobs))] if env_steps else []
    return {
        "ensembles": rows,
        "env_steps": steps,
        "virtual_transition_bytes": virtual_transition_bytes(),
        "threads": th.get_num_threads(),
    }


def print_tables(measured: dict[str, Any]) -> None:
    print(
        f"\n### Ensembles of {ENSEMBLE_SIZE} ({measured['threads']} torch threads)\n| device | ensemble | measure | batched | loop | batched / loop |"
        "\n|---|---|---|---|---|---|"
    )
    for r in measured["ensembles"]:
        print(
            f"| {r['device']} | {r['ensemble']} | {r['measure']} | {r['batched']:.1f} | {r['loop']:.1f} | {r['batched'] / r['loop']:.2f} |"
        )
    if measured["env_steps"]:
        print(
            "\n### Env steps per CPU second on uambrl/Urban-v0\n| device | algorithm | env steps/s | ratio to SAC |\n|---|---|---|---|"
        )
        sac = {r["device"]: r["env_steps_per_cpu_s"] for r in measured["env_steps"] if r["algorithm"] == "sac"}
        for r in measured["env_steps"]:
            print(
                f"| {r['device']} | {r['algorithm']} | {r['env_steps_per_cpu_s']:.1f} | {r['env_steps_per_cpu_s'] / sac[r['device']]:.2f} |"
            )
    per_transition = measured["virtual_transition_bytes"]
    print(
        f"\nmemory per virtual transition in D_M (uint8 images, Dict obs): {per_transition:.0f} bytes "
        f"({per_transition * 1e5 / 2**20:.0f} MiB per 100k transitions)"
    )


RESULTS = Path("benchmarks/results/ensemble_throughput")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--rollout-batches", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--env-steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds per workload; the best counts")
    parser.add_argument("--min-seconds", type=float, default=0.5, help="seconds per round at least")
    parser.add_argument("--tag", default="", help="names this measurement (part of the file name)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.threads:
        th.set_num_threads(args.threads)
    settings = {
        "batch": args.batch,
        "rollout_batches": args.rollout_batches,
        "env_steps": args.env_steps,
        "devices": ["cpu"] + (["cuda"] if th.cuda.is_available() else []),
        "jobs": str(args.out / "jobs"),
        "rounds": args.rounds,
        "min_seconds": args.min_seconds,
    }
    path = run_measurement("ensemble_throughput", throughput, settings, 0, args.out, args.tag or f"threads{th.get_num_threads()}")
    print_tables(json.loads(path.read_text())["measurements"])
    print(f"\nwrote {path}")


if __name__ == "__main__":
    main()
