"""The Ray launcher of sb3-uambrl-paper runs the same job function as the local launcher: the UA-MBRL smoke job
writes the same result file both ways, timing aside. Its own file, so the test runner's workers take it
beside the smoke profile of tests/test_paper.py."""

from __future__ import annotations

import json

import pytest

from sb3_uambrl.experiments import paper

#: what two runs of one job may differ in: the time they took and where they ran
TIMING = ("cpu_s", "wall_s", "machine")


def without_timing(path) -> dict:
    result = json.loads(path.read_text())
    return {key: value for key, value in result.items() if key not in TIMING}


def test_ray_launcher_writes_what_the_local_launcher_wrote(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray", reason="ray is in the [test] extra")
    monkeypatch.setenv("RAY_worker_niceness", "0")  # Ray nices its workers (15), which starves them beside other tests
    local, remote = (paper.make_profile("smoke", tmp_path / name) for name in ("local", "ray"))
    for profile in (local, remote):
        profile.jobs = [job for job in profile.jobs if job.variant.label == "UA-MBRL"]  # one job, one Ray worker
    assert len(local.jobs) == 1
    written_locally = paper.run_profile(local, workers=1)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        written = paper.run_profile(remote, launcher="ray")
    finally:
        ray.shutdown()
    assert (
        sorted(p.name for p in written)
        == sorted(p.name for p in written_locally)
        == sorted(f"{job.name}.json" for job in local.jobs)
    )
    for path in written:  # the same job function: the same result, timing aside
        assert without_timing(path) == without_timing(tmp_path / "local" / path.name), path.name
