"""benchmarks/driving_defaults.py: its configurations are runner jobs over the shipped SAC entry, and its table
reads their result files alone."""

from __future__ import annotations

from benchmarks.driving_defaults import CONFIGS, ENV_ID, row, summarize
from sb3_uambrl.experiments.driving_jobs import algorithm_kwargs, write_result_file


def test_each_configuration_changes_only_the_learning_rate_and_the_entropy_coefficient():
    shipped, wrappers = algorithm_kwargs("sac", ENV_ID, 0, None)
    for overrides in CONFIGS.values():
        kwargs, same_wrappers = algorithm_kwargs("sac", ENV_ID, 0, overrides)
        assert same_wrappers == wrappers and {k for k in kwargs if kwargs[k] != shipped.get(k)} <= {"learning_rate", "ent_coef"}


def test_the_table_reads_first_steps_past_each_car_and_the_last_window(tmp_path):
    episodes = [{"step": 100 * (i + 1), "cars_passed": cars, "success": cars == 3} for i, cars in enumerate([0, 1, 1, 2, 3, 3])]
    result = {
        "job": {"algo": "sac", "tag": "lr-zoo", "seed": 0, "overrides": CONFIGS["zoo"]},
        "episodes": episodes,
        "evals": [{"step": 300, "progress": 0.4}, {"step": 600, "progress": 0.9}],
        "cpu_s": {"train_total": 120.0},
    }
    assert row(result, window=2) == {
        "config": "zoo",
        "seed": 0,
        "lr": 3e-4,
        "ent_coef": "auto",
        "first_car1": 200,
        "first_car2": 400,
        "first_car3": 500,
        "first_success": 500,
        "episodes": 6,
        "last_cars": 3.0,
        "last_success": 1.0,
        "best_eval_progress": 0.9,
        "final_eval_progress": 0.9,
        "cpu_min": 2.0,
    }
    write_result_file(tmp_path / "sac-lr-zoo_Urban-v0_s0_600.json", result)
    assert "| zoo | 0 | 0.0003 | auto | 200 | 400 | 500 | 500 | 6 |" in summarize(tmp_path, window=2)
