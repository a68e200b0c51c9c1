"""What Table I's image decoder costs: the paper's image ensemble with and without it (not a test).

``ImageEnsembleModel(image_head=False)`` keeps the encoders, the physical branch and the heads but no
deconvolutions; ``virtual_image="ego_motion"`` never reads the decoder's frame. In one process, in
alternating rounds (best round of each, as ``ensemble_throughput.py``), on ``uambrl/Urban-v0``'s
spaces: one refit step (eq. 4 loss, backward, Adam) of all 5 members at the model batch, and one
rollout step (forward of all members) for a batch of start states.

    python benchmarks/decoder_cost.py --threads 1
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch as th
from ensemble_throughput import ENSEMBLE_SIZE, best_seconds_per_call

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel


def workloads(image_head: bool, batch: int, rollout_batch: int, device: str):
    env = gym.make("uambrl/Urban-v0")
    model = ImageEnsembleModel(
        env.observation_space, env.action_space, ENSEMBLE_SIZE, image_head=image_head, residual_image=image_head
    ).to(device)  # the shipped YAML's decoder is residual
    optimizer = th.optim.Adam(model.parameters(), lr=5e-4)
    generator = th.Generator().manual_seed(0)

    def batch_of(lead):
        image = th.randint(0, 256, (*lead, 1, 64, 64), generator=generator, dtype=th.uint8).float().to(device)
        return {"image": image, "physical": th.randn(*lead, 3, generator=generator).to(device)}, (
            th.rand(*lead, 1, generator=generator) * 2 - 1
        ).to(device)

    obs, actions = batch_of((ENSEMBLE_SIZE, batch))
    next_obs, _ = batch_of((ENSEMBLE_SIZE, batch))
    rewards, terminals = th.randn(ENSEMBLE_SIZE, batch, device=device), th.zeros(ENSEMBLE_SIZE, batch, device=device)
    starts, start_actions = batch_of((rollout_batch,))

    def refit_step():
        loss, _ = model.loss(obs, actions, next_obs, rewards, terminals)
        optimizer.zero_grad()
        loss.sum().backward()
        optimizer.step()

    @th.no_grad()
    def rollout_step():
        model(starts, start_actions)

    return refit_step, rollout_step, sum(p.numel() for p in model.parameters())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=128, help="model batch per member (the driving YAML's)")
    parser.add_argument("--rollout-batch", type=int, default=64, help="start states per rollout step (n_rollouts)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--device", default="cuda" if th.cuda.is_available() else "cpu")
    args = parser.parse_args()
    if args.threads:
        th.set_num_threads(args.threads)
    full_refit, full_rollout, full_params = workloads(True, args.batch, args.rollout_batch, args.device)
    lean_refit, lean_rollout, lean_params = workloads(False, args.batch, args.rollout_batch, args.device)
    refit = best_seconds_per_call(full_refit, lean_refit)
    rollout = best_seconds_per_call(full_rollout, lean_rollout)
    print(
        f"device {args.device}, {th.get_num_threads()} threads, model batch {args.batch} x {ENSEMBLE_SIZE}, "
        f"rollout batch {args.rollout_batch}"
    )
    print("| workload | with decoder (Table I) | image_head=False | ratio |")
    print("|---|---|---|---|")
    print(f"| refit step (ms) | {refit[0] * 1e3:.1f} | {refit[1] * 1e3:.1f} | {refit[0] / refit[1]:.2f} |")
    print(f"| rollout step (ms) | {rollout[0] * 1e3:.2f} | {rollout[1] * 1e3:.2f} | {rollout[0] / rollout[1]:.2f} |")
    print(f"| parameters | {full_params:,} | {lean_params:,} | {full_params / lean_params:.2f} |")


if __name__ == "__main__":
    main()
