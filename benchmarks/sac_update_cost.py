"""What one SAC update costs in SAC and in UA-MBRL, side by side in one process (not a test).

The driving jobs time SAC's updates inside each run, and UA-MBRL's read 89-92 ms per env step where SAC's own
runs read 77-85, on a machine shared with other jobs. This separates what the algorithm adds from the sharing.
It builds SB3's SAC from ``sac.yml`` and UAMBRLSAC from ``uambrl_sac.yml`` (their ``--env`` entries, each on its
own observation: UA-MBRL's holds the road users' boxes), fills each D_E with the same ``--rows`` random-action
steps (``learning_starts`` above them: no update, no fit), then times, interleaved round by round:

* SAC's ``train(--updates)``;
* UA-MBRL's ``train(--updates)`` with D_M empty (every batch from D_E alone);
* UA-MBRL's ``train(--updates)`` with D_M holding ``--virtual-rows`` rows (copies of D_E's, so no fit is timed),
  each batch mixed at its ``real_ratio`` (Table I line 13);

and, for each, the batch sampling alone (``--updates`` calls of ``sample(batch_size)``). CPU ms per update of this
process, the minimum over ``--rounds``.

    python benchmarks/sac_update_cost.py --rows 5000 --updates 200 --rounds 3
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np
import torch as th
from stable_baselines3 import SAC

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, make_training_env, yaml_env_config
from sb3_uambrl.uambrl.mixed_sampler import MixedSampler


def build(algo: str, env_id: str, rows: int, seed: int) -> SAC:
    """The YAML entry's agent with ``rows`` random-action steps in D_E and its logger set up."""
    kwargs, wrappers = algorithm_kwargs(algo, env_id, seed, {"learning_starts": rows + 1})
    env = make_training_env(env_id, wrappers, yaml_env_config(algo, env_id), None, seed)
    model = (UAMBRLSAC if algo == "uambrl_sac" else SAC)(env=env, **kwargs)
    model.learn(rows)
    return model


def fill_model_buffer(model: UAMBRLSAC, rows: int) -> None:
    """D_M holding ``rows`` copies of D_E's rows: what sampling reads, without a fit."""
    real = model.replay_buffer
    n = min(rows, real.size())
    index = np.arange(n)

    def rows_of(array):
        return {key: value[index, 0] for key, value in array.items()} if isinstance(array, dict) else array[index, 0]

    model.model_buffer.extend(
        rows_of(real.observations), rows_of(real.next_observations), real.actions[index, 0], real.rewards[index, 0],
        real.dones[index, 0],
    )  # fmt: skip


def cpu_ms_per_update(function: Callable[[], None], updates: int) -> float:
    started = time.process_time()
    function()
    return 1000.0 * (time.process_time() - started) / updates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=5000, help="random-action steps in D_E")
    parser.add_argument("--virtual-rows", type=int, default=5000, help="rows in D_M for the mixed batches")
    parser.add_argument("--updates", type=int, default=200, help="SAC updates per timed call")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--env", default="uambrl/Urban-v0", help="a task with entries in sac.yml and uambrl_sac.yml")
    args = parser.parse_args()
    th.set_num_threads(1)
    sac = build("sac", args.env, args.rows, args.seed)
    uambrl = build("uambrl_sac", args.env, args.rows, args.seed)
    batch = sac.batch_size

    def sampler() -> MixedSampler:
        return MixedSampler(uambrl.replay_buffer, uambrl.model_buffer, uambrl.real_ratio, uambrl.mixing, uambrl._mixing_rng)

    def sample(buffer: Callable) -> Callable[[], None]:
        def draw() -> None:
            source = buffer()
            for _ in range(args.updates):
                source.sample(batch)

        return draw

    def train(model: SAC) -> Callable[[], None]:
        return lambda: model.train(args.updates, batch)

    best: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(lambda: np.inf))
    shares: dict[str, float] = {}
    for _ in range(args.rounds):
        for name, model_buffer_rows in (("SAC", None), ("UA-MBRL, D_M empty", 0), ("UA-MBRL, D_M filled", args.virtual_rows)):
            if model_buffer_rows is None:
                parts = {"sampling": sample(lambda: sac.replay_buffer), "SAC update": train(sac)}
            else:
                uambrl.model_buffer.reset()
                fill_model_buffer(uambrl, model_buffer_rows)
                shares[name] = sampler().virtual_share()
                parts = {"sampling": sample(sampler), "SAC update": train(uambrl)}
            for part, function in parts.items():
                best[name][part] = min(best[name][part], cpu_ms_per_update(function, args.updates))
    names = list(best)
    print(
        f"\nD_E {args.rows} rows, batch {batch}, {args.updates} updates per call, CPU ms per update, min of {args.rounds}"
        f" rounds; D_M's share of a batch: {', '.join(f'{n}: {s:.2f}' for n, s in shares.items())}\n"
        f"| part | {' | '.join(names)} | ratio to SAC |\n|---|{'---|' * len(names)}---|"
    )
    for part in ("sampling", "SAC update"):
        values = [best[name][part] for name in names]
        ratios = " / ".join(f"{value / values[0]:.2f}" for value in values[1:])
        print(f"| {part} | {' | '.join(f'{value:.2f}' for value in values)} | {ratios} |")


if __name__ == "__main__":
    main()
