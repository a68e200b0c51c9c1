"""benchmarks/uncertainty_calibration.py: a runner job with its probe riding along writes the probe's rows."""

from __future__ import annotations

import json

import pytest

from benchmarks.uncertainty_calibration import run
from sb3_uambrl.experiments.driving_jobs import run_job


def test_a_smoke_job_keeps_the_probes_rows_before_and_after_a_refit(tmp_path):
    path = run(
        "pendulum",
        420,
        0,
        starts=[150],
        window=50,
        params={"model_fit_kwargs": {"max_gradient_steps": 5}},
        tag="smoke",
        out=tmp_path,
    )
    result = json.loads(path.read_text())
    assert path.name == "uambrl_sac-calibration-smoke_Pendulum-v1_s0_420.json"
    assert result["job"]["probe"] == "benchmarks.uncertainty_calibration.CalibrationProbe"
    labels = [row["label"] for row in result["probe"]["rows"]]
    assert labels[0] == "before first refit" and labels[1].startswith("after refit")
    assert all(row["error"] > 0 for row in result["probe"]["rows"])


def test_a_probe_job_writes_no_checkpoints(tmp_path):
    with pytest.raises(ValueError, match="checkpoint_freq=0"):
        run_job("sac", "Pendulum-v1", 0, 10, tmp_path, probe="benchmarks.uncertainty_calibration.CalibrationProbe")
