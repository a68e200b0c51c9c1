"""Which σ² ranks the model's real error? Candidate signals on saved snapshots (not a test).

Reads the snapshots ``benchmarks/uncertainty_calibration.py --snapshots DIR`` saves after chosen
refits (the ensemble, D_E with its holdout slots and bootstrap counts, the next real transitions)
and ranks, per snapshot, each candidate σ² against the per-transition squared error of the
ensemble mean (Spearman), on D_E's held-out rows (never trained on: where rollouts start) and on the
next transitions the agent collected. Candidates:

* ``disagreement``: eq. (16), the shipped signal;
* ``change``: the squared norm of the predicted (standardised) change, a heteroscedasticity proxy;
* ``knn``: mean distance to the 5 nearest training rows in the error model's features (pooled
  image, vectors, action; standardised);
* ``error_model``: :class:`~sb3_uambrl.models.error_model.ErrorModel` (``uncertainty="error_model"``)
  fitted from scratch on the snapshot's out-of-bag errors (``--gradient-steps``; the agent warm-starts
  it across refits instead). Nothing held out is fitted.

    python benchmarks/uncertainty_calibration.py --task pendulum --steps 2500 --window 300 --snapshots /tmp/snap
    python benchmarks/sigma2_candidates.py /tmp/snap/*.pt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_uambrl.models.ensemble_training import TransitionData
from sb3_uambrl.models.error_model import ERROR_MODEL_DEFAULTS, ErrorModel, out_of_bag_targets

sys.path.insert(0, str(Path(__file__).parent))
from uncertainty_calibration import spearman  # noqa: E402

CANDIDATES = ("disagreement", "change", "knn", "error_model")


@th.no_grad()
def measure(
    ensemble, error_model: ErrorModel, data: TransitionData, member_variance: float, chunk: int = 256
) -> dict[str, th.Tensor]:
    """Per row: σ² (eq. 16), the ensemble mean's error, the error model's features and the predicted change."""
    keys: dict[str, list] = {"sigma2": [], "error": [], "features": [], "change": []}
    for start in range(0, len(data), chunk):
        batch = data.select(th.arange(start, min(start + chunk, len(data))))
        prediction = ensemble(batch.observations, batch.actions)
        sigma2 = ensemble.uncertainty(prediction, member_variance)
        keys["sigma2"].append(sigma2)
        keys["error"].append(
            ensemble.prediction_error(
                prediction, batch.observations, batch.next_observations, batch.rewards, terminals=batch.terminals
            )
        )
        keys["features"].append(error_model.features(batch.observations, batch.actions, sigma2))
        keys["change"].append((prediction.normalized.mean(dim=0) ** 2).mean(dim=-1))
    return {k: th.cat(v) for k, v in keys.items()}


def knn_distance(train: th.Tensor, query: th.Tensor, k: int = 5) -> th.Tensor:
    """Mean distance to the ``k`` nearest training rows, in standardised feature units (σ² left out)."""
    mean, std = train.mean(0), train.std(0).clamp_min(1e-6)
    return th.cdist((query - mean) / std, (train - mean) / std).topk(min(k, len(train)), largest=False).values.mean(dim=1)


def space_of(observations) -> spaces.Space:
    """A Box (or Dict of Boxes) of the rows' shapes, for snapshots saved without the agent's space."""
    if isinstance(observations, dict):
        return spaces.Dict({key: space_of(value) for key, value in observations.items()})
    return spaces.Box(-np.inf, np.inf, tuple(observations.shape[1:]))


def study(path: str, gradient_steps: int) -> dict:
    snap = th.load(path, weights_only=False)
    ensemble, d_e, holdout, counts = snap["ensemble"], snap["d_e"], snap["holdout"], snap["counts"]
    ensemble.eval()
    member_variance = snap["member_variance"]
    continuing = d_e.terminals.reshape(-1).numpy() < 0.5
    train_rows, test_rows = np.flatnonzero(~holdout & continuing), np.flatnonzero(holdout & continuing)
    observation_space = snap.get("observation_space") or space_of(d_e.observations)
    th.manual_seed(0)
    error_model = ErrorModel(
        observation_space,
        snap["d_e"].actions.shape[-1],
        ERROR_MODEL_DEFAULTS["hidden_sizes"],
        ERROR_MODEL_DEFAULTS["pooled_size"],
    )
    train_data = d_e.select(th.as_tensor(train_rows))
    features, log_errors = out_of_bag_targets(ensemble, error_model, train_data, counts[train_rows], member_variance)
    optimizer = th.optim.Adam(error_model.parameters(), lr=ERROR_MODEL_DEFAULTS["learning_rate"])
    error_model.fit(optimizer, features, log_errors, gradient_steps, ERROR_MODEL_DEFAULTS["batch_size"], np.random.default_rng(0))
    train = measure(ensemble, error_model, train_data, member_variance)
    sets = {"holdout": d_e.select(th.as_tensor(test_rows)) if len(test_rows) >= 8 else None, "next": snap["next"]}
    row: dict = {
        "file": Path(path).name,
        "step": snap["step"],
        "fits": snap["fits"],
        "train_rows": len(train_rows),
        "out_of_bag_rows": len(log_errors),
    }
    for name, data in sets.items():
        if data is None:
            continue
        m = measure(ensemble, error_model, data, member_variance)
        with th.no_grad():
            candidates = {
                "disagreement": m["sigma2"],
                "change": m["change"],
                "knn": knn_distance(train["features"][:, :-1], m["features"][:, :-1]),
                "error_model": error_model(m["features"])[:, 0],
            }
        row[f"{name}_n"] = len(m["error"])
        for candidate, values in candidates.items():
            row[f"{name}_{candidate}"] = spearman(values.numpy(), m["error"].numpy())
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("snapshots", nargs="+")
    parser.add_argument("--gradient-steps", type=int, default=5000, help="the error model's steps, from scratch, per snapshot")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    rows = sorted((study(p, args.gradient_steps) for p in args.snapshots), key=lambda r: r["step"])
    print("| step | fits | " + " | ".join(f"{s}: {c}" for s in ("holdout", "next") for c in CANDIDATES) + " |")
    print("|---" * (2 + 2 * len(CANDIDATES)) + "|")
    for r in rows:
        print(
            f"| {r['step']} | {r['fits']} | "
            + " | ".join(f"{r.get(f'{s}_{c}', float('nan')):.2f}" for s in ("holdout", "next") for c in CANDIDATES)
            + " |"
        )
    if args.out:
        Path(args.out).write_text(json.dumps({"gradient_steps": args.gradient_steps, "rows": rows}, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
