"""benchmarks/termination_detection.py's training mode: a random-driver measurement job, then a runner job with the
refit probe riding along, each one result file in the runner's schema."""

from __future__ import annotations

import json

from benchmarks.termination_detection import main


def test_a_smoke_run_writes_the_random_driver_and_the_probed_training_job(tmp_path):
    params = {"learning_starts": 60, "batch_size": 8, "model_fit_kwargs": {"max_gradient_steps": 2}, "buffer_size": 300}
    main(
        [
            *"--steps 100 --random-steps 60 --negatives 20 --params".split(),
            json.dumps(params),
            *"--tag smoke --out".split(),
            str(tmp_path),
        ]
    )
    driver = json.loads((tmp_path / "termination_random_driver-smoke_s1.json").read_text())
    assert driver["job"]["settings"] == {"steps": 60} and driver["measurements"]["steps"] == 60
    job = json.loads((tmp_path / "uambrl_sac-termination-smoke_Urban-v0_s1_100.json").read_text())
    (point,) = job["probe"]["points"]  # one refit, at learning_starts
    assert point["step"] == 60 and point["terminal"] + point["other"] > 0 and 0 <= point["real_fpr"] <= 1
