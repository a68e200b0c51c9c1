"""benchmarks/sample_efficiency.py: its sides are jobs of the one runner, and its report reads their result files
alone (steps to the threshold, their median ratio over shared seeds, the mean evaluation return, CPU per step
without the evaluations)."""

from __future__ import annotations

from benchmarks.sample_efficiency import main, mean_return, report, side_of, side_tag
from sb3_uambrl.experiments.driving_jobs import load_results


def result(algo: str, tag: str, seed: int, returns: list[float], cpu: float) -> dict:
    steps = 250 * len(returns)
    return {
        "job": {"algo": algo, "env_id": "Pendulum-v1", "seed": seed, "steps": steps, "tag": tag},
        "evals": [{"step": 250 * (i + 1), "return_mean": r} for i, r in enumerate(returns)],
        "cpu_s": {
            "train_total": (cpu + 0.1) * steps,
            "evaluation": 0.1 * steps,
            "sac_updates": 0.2 * steps,
            **({"model_fits": 0.05 * steps, "rollouts": 0.05 * steps} if algo != "sac" else {}),
        },
    }


def test_report_pairs_seeds_and_prints_steps_ratio_mean_return_and_cpu_without_evaluations():
    results = [
        result("sac", "gs10", 0, [-1000, -500, -150, -120], 0.2),
        result("uambrl_sac", "gs10", 0, [-900, -180, -130, -120], 0.3),
        result("sac", "gs10", 1, [-1200, -900, -600, -190], 0.2),
        result("uambrl_sac", "gs10", 1, [-1100, -800, -300, -150], 0.3),
    ]
    assert mean_return(results[0]) == (-1000 - 500 - 150 - 120) / 4
    table = report(results, -200.0)
    assert "| 10 | 1000 | SAC | 2 | 0: 750, 1: 1000 |" in table
    # median of the per-seed ratios 1.5 and 1.0; mean returns (-442.5 - 722.5) / 2 and (-332.5 - 587.5) / 2
    assert (
        "| 10 | 1000 | UA-MBRL | 2 | 0: 500, 1: 1000 | 1.25 | -582 / -460 | 200.00 / 300.00 | 1.50 | 200.00 / 50.00 / 50.00 |"
        in table
    )


def test_tags_name_the_side_and_its_variant():
    assert (
        side_tag("mab5", 10) == "gs10-h5"
        and side_tag("uambrl", 1, "omega5") == "gs1-omega5"
        and side_tag("sac", 1, "omega5") == "gs1"
    )
    assert side_of({"job": {"algo": "mab_sac", "tag": "gs10-h10"}}) == (10, "mab10", "")
    assert side_of({"job": {"algo": "uambrl_sac", "tag": "gs1-omega5"}}) == (1, "uambrl", "omega5")


def test_a_smoke_run_writes_one_runner_result_file_per_side(tmp_path, capsys):
    main(
        [
            *"run --sides sac exact --seeds 0 --gradient-steps 1 --budget 140 --eval-freq 70 --episodes 1 --out".split(),
            str(tmp_path),
        ]
    )
    files = sorted(r["file"] for r in load_results(tmp_path))
    assert files == ["sac-gs1_Pendulum-v1_s0_140.json", "uambrl_sac_exact-gs1_Pendulum-v1_s0_140.json"]
    assert "| 1 | 140 | exact-model UA-MBRL | 1 |" in capsys.readouterr().out
