"""What a refit and an injection of a shipped YAML entry cost, part by part (not a test).

Builds UAMBRLSAC from the shipped ``--env`` entry (``uambrl/Urban-v0`` by default), fills D_E with ``--rows``
steps of random actions (``learning_starts`` above them: no SAC update, no fit), then times, in one process and
interleaved round by round, a refit split into its parts (the batched gradient steps of eq. (4), the
normalisers, the calibration on held-out rows, the k-step diagnostics, and the job runner's holdout
diagnostics) and an injection (Table I lines 7-12), for two implementations of the same numbers:

* the image model (driving): the members' convolutions as one grouped convolution (``groups=N``, the 0.1
  implementation, kept here as the baseline) and one member at a time (the library's);
* the vector model (MuJoCo): the gradient-free forward over the whole batch in one pass, and in chunks of
  ``ROWS_PER_CHUNK`` rows (the library's).

CPU seconds of this process, the minimum over ``--rounds``.

    python benchmarks/refit_cost.py --rows 15000 --rounds 3
    python benchmarks/refit_cost.py --env Hopper-v5 --rows 5000 --rounds 1
"""

from __future__ import annotations

import argparse
import copy
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

import sb3_uambrl.uambrl.model_fitting as algorithm_module
from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, holdout_diagnostics, make_training_env, yaml_env_config
from sb3_uambrl.models import batched_mlp
from sb3_uambrl.models.image_ensemble import ImageEnsembleModel, grouped_convolutions

PER_MEMBER = ImageEnsembleModel.__dict__["_convolve"]
CHUNK = batched_mlp.ROWS_PER_CHUNK


def use_convolutions(implementation: Any) -> Callable[[], None]:
    return lambda: setattr(ImageEnsembleModel, "_convolve", implementation)


def use_chunks(rows: int) -> Callable[[], None]:
    return lambda: setattr(batched_mlp, "ROWS_PER_CHUNK", rows)


#: per kind of model: the baseline, then the library's implementation (each sets itself up when called)
IMPLEMENTATIONS = {
    "image": {"grouped (0.1)": use_convolutions(staticmethod(grouped_convolutions)), "per member": use_convolutions(PER_MEMBER)},
    "vector": {"one pass": use_chunks(10**12), f"{CHUNK}-row chunks": use_chunks(CHUNK)},
}


def timed(seconds: dict[str, float], name: str, function: Callable) -> Callable:
    def run(*args: Any, **kwargs: Any) -> Any:
        started = time.process_time()
        try:
            return function(*args, **kwargs)
        finally:
            seconds[name] += time.process_time() - started

    return run


def stored_next_states(buffer: Any) -> np.ndarray:
    """D_M's next states, one flat row per stored transition (every key of a Dict buffer)."""
    n, states = buffer.size(), buffer.next_observations
    parts = states.values() if isinstance(states, dict) else [states]
    return np.concatenate([part[:n].reshape(n, -1).astype(np.float64) for part in parts], axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rows", type=int, default=15000, help="random-action steps in D_E")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--env", default="uambrl/Urban-v0", help="a task with a shipped uambrl_sac.yml entry")
    args = parser.parse_args()
    th.set_num_threads(1)
    kwargs, wrappers = algorithm_kwargs("uambrl_sac", args.env, args.seed, {"learning_starts": args.rows + 1})
    env = make_training_env(args.env, wrappers, yaml_env_config("uambrl_sac", args.env), None, args.seed)
    model = UAMBRLSAC(env=env, **kwargs)
    implementations = IMPLEMENTATIONS["image" if isinstance(model.ensemble, ImageEnsembleModel) else "vector"]
    model.learn(args.rows)
    model.model_diagnostics_freq = 1  # every refit runs every part here
    model.fit_model()
    seconds: dict[str, float] = {}
    stored: dict[str, Any] = {}
    best: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(lambda: np.inf))
    parts = {
        "gradient steps (eq. 4)": (algorithm_module, "fit_ensemble"),
        "calibration": (model, "calibrate_uncertainty"),
        "k-step diagnostics": (algorithm_module, "multistep_error"),
        "normalisers": (model.ensemble, "fit_normalizers"),
    }
    for owner, attribute in parts.values():
        setattr(owner, attribute, timed(seconds, attribute, getattr(owner, attribute)))
    for _ in range(args.rounds):
        for name, use in implementations.items():
            use()
            seconds.clear()
            seconds.update({attribute: 0.0 for _, attribute in parts.values()})
            started = time.process_time()
            model.fit_model()
            seconds["refit"] = time.process_time() - started
            started = time.process_time()
            holdout_diagnostics(model)
            seconds["job's holdout diagnostics"] = time.process_time() - started
            for key, value in seconds.items():
                best[name][key] = min(best[name][key], value)
        # the injections like for like: the same model, D_M and random state for each implementation
        generators, model_buffer = (th.get_rng_state(), np.random.get_state()), copy.deepcopy(model.model_buffer)
        for name, use in implementations.items():
            use()
            th.set_rng_state(generators[0])
            np.random.set_state(generators[1])
            model.model_buffer = copy.deepcopy(model_buffer)
            started = time.process_time()
            model.inject_rollouts()
            best[name]["injection"] = min(best[name]["injection"], time.process_time() - started)
            stored[name] = stored_next_states(model.model_buffer)
    list(implementations.values())[-1]()  # the library's again
    rows = ["refit", *(attribute for _, attribute in parts.values()), "job's holdout diagnostics", "injection"]
    labels = {attribute: label for label, (_, attribute) in parts.items()}
    names = list(implementations)
    print(
        f"\nD_E {model.replay_buffer.size()} rows, {model.model_gradient_step_cap()} gradient steps per refit, "
        f"{model.n_rollouts} rollouts of {model._truncation.max_steps} steps per injection; CPU s, min of {args.rounds}\n"
        f"| part | {' | '.join(names)} | ratio |\n|---|---|---|---|"
    )
    for row in rows:
        a, b = best[names[0]][row], best[names[1]][row]
        print(f"| {labels.get(row, row)} | {a:.3f} | {b:.3f} | {b / a:.2f} |")
    first, second = (stored[name] for name in names)
    same = first.shape == second.shape and bool(np.array_equal(first, second))
    print(
        "\nRefits follow one another (each starts from the last one's weights, and early stopping sees that). The "
        f"injections start from the same state: their stored next states are {'the same, bit for bit' if same else 'not the same'}"
        + ("" if same or first.shape != second.shape else f" (largest difference {float(np.abs(first - second).max()):.2e})")
    )


if __name__ == "__main__":
    main()
