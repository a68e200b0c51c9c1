"""benchmarks/ensemble_throughput.py: one measurement job, whose env-steps part is two jobs of the one runner."""

from __future__ import annotations

import json

from benchmarks.ensemble_throughput import CASES, main


def test_a_smoke_run_writes_one_measurement_file_and_the_runner_jobs(tmp_path):
    main(
        [*"--batch 4 --rollout-batches 8 --env-steps 30 --rounds 1 --min-seconds 0.001 --tag smoke --out".split(), str(tmp_path)]
    )
    result = json.loads((tmp_path / "ensemble_throughput-smoke_s0.json").read_text())
    measured = result["measurements"]
    assert result["job"]["settings"]["env_steps"] == 30 and {r["ensemble"] for r in measured["ensembles"]} == set(CASES)
    assert all(r["batched"] > 0 and r["loop"] > 0 for r in measured["ensembles"])
    assert [r["algorithm"] for r in measured["env_steps"]] == ["sac", "uambrl_sac"] and measured[
        "virtual_transition_bytes"
    ] > 4096
    assert sorted(p.name for p in (tmp_path / "jobs").glob("*.json")) == [
        "sac-throughput-cpu_Urban-v0_s0_30.json",
        "uambrl_sac-throughput-cpu_Urban-v0_s0_30.json",
    ]
