"""Checkpoints of driving jobs: written whole or not at all, and a job stopped after one and run again
writes the result file it writes without a stop (timing aside), for SAC and UA-MBRL."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from stable_baselines3 import SAC
from stable_baselines3.common.utils import set_random_seed

from sb3_uambrl.experiments import checkpoints, driving_jobs
from sb3_uambrl.experiments.checkpoints import checkpoint_folder, read_checkpoint, remove_checkpoint, write_checkpoint
from sb3_uambrl.experiments.driving_jobs import job_name, run_job

REPO = Path(driving_jobs.__file__).resolve().parents[2]
SAC_JOB = {
    "algo": "sac",
    "env_id": "uambrl/Urban-v0",
    "seed": 0,
    "steps": 100,
    "eval_freq": 50,
    "eval_episodes": 1,
    "final_episodes": 0,  # the straight road only: the final evaluation is not what these tests check
    "overrides": {"learning_starts": 50, "batch_size": 8, "buffer_size": 1000},
}
UAMBRL_JOB = {
    **SAC_JOB,
    "algo": "uambrl_sac",
    "steps": 150,
    "overrides": {
        **SAC_JOB["overrides"],
        "model_fit_kwargs": {"max_gradient_steps": 2, "diagnostics_freq": 1},
        "n_rollouts": 4,
        "rollout_freq": 25,
        "model_train_freq": 50,
        "model_buffer_size": 500,
    },
}
#: what a resumed job's result file may differ in: its timing, and the record that it was resumed
TIMING = ("cpu_s", "wall_s", "resumes")
#: run_job in a fresh process that dies (no unwinding, no cleanup) right after its first checkpoint is written
STOPPED_RUN = """
import json, os, sys
import torch as th
th.set_num_threads(1)
from sb3_uambrl.experiments import checkpoints, driving_jobs
write = checkpoints.write_checkpoint
def write_then_die(*args, **kwargs):
    write(*args, **kwargs)
    os._exit(3)
checkpoints.write_checkpoint = write_then_die
driving_jobs.run_job(**json.loads(sys.argv[1]))
"""


class Stopped(Exception):
    pass


def without_timing(path: Path) -> dict:
    result = json.loads(path.read_text())
    for key in TIMING:
        result.pop(key, None)
    return result


def test_a_checkpoint_replaces_the_last_one_whole_and_a_half_written_one_is_never_read(tmp_path):
    settings = {"algo": "sac", "seed": 0, "overrides": {"gamma": 0.9}}
    folder = checkpoint_folder(tmp_path / "job.json")
    assert folder == tmp_path / "job.checkpoint" and read_checkpoint(folder, settings) is None
    write_checkpoint(folder, settings, 1, {"x": 1})
    write_checkpoint(folder, settings, 2, {"x": 2})
    meta, state = read_checkpoint(folder, settings)
    assert meta["step"] == 2 and state == {"x": 2} and [p.name for p in tmp_path.iterdir()] == ["job.checkpoint"]
    # a stop mid-write leaves the temporary folder: never read, replaced by the next write
    half = tmp_path / "job.checkpoint.tmp"
    half.mkdir()
    (half / "job.json").write_text(json.dumps({"format": checkpoints.CHECKPOINT_FORMAT, "step": 3, "settings": settings}))
    (half / "state.pkl").write_bytes(b"\x80\x05half")
    assert read_checkpoint(folder, settings)[1] == {"x": 2}
    # a stop between the two renames: the last whole checkpoint is the one moved aside
    folder.rename(tmp_path / "job.checkpoint.old")
    assert read_checkpoint(folder, settings)[1] == {"x": 2}
    write_checkpoint(folder, settings, 4, {"x": 4})
    assert read_checkpoint(folder, settings)[1] == {"x": 4} and [p.name for p in tmp_path.iterdir()] == ["job.checkpoint"]
    with pytest.raises(ValueError, match=r"overrides=\{'gamma': 0.9\} there, \{'gamma': 0.99\} here"):
        read_checkpoint(folder, {**settings, "overrides": {"gamma": 0.99}})
    half.mkdir()
    remove_checkpoint(folder)
    assert not any(tmp_path.iterdir())


def test_a_killed_uambrl_job_resumes_to_the_result_file_of_an_uninterrupted_one(tmp_path):
    """The first run dies in its own process right after the checkpoint at step 75 (of 150); this process,
    which has run the uninterrupted job before, resumes it: everything is restored from the checkpoint."""
    reference = run_job(**UAMBRL_JOB, out_dir=tmp_path / "whole", checkpoint_freq=0)
    out = tmp_path / "stopped"
    job = json.dumps({**UAMBRL_JOB, "out_dir": str(out), "checkpoint_freq": 75})
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]), "OMP_NUM_THREADS": "1"}
    stopped = subprocess.run([sys.executable, "-c", STOPPED_RUN, job], env=env, capture_output=True, text=True, timeout=300)
    assert stopped.returncode == 3, stopped.stdout + stopped.stderr
    folder = checkpoint_folder(out / reference.name)
    assert json.loads((folder / "job.json").read_text())["step"] == 75 and not (out / reference.name).exists()
    resumed = run_job(**UAMBRL_JOB, out_dir=out, checkpoint_freq=75)
    result = json.loads(resumed.read_text())
    assert [r["step"] for r in result["resumes"]] == [75]
    assert without_timing(resumed) == without_timing(reference)
    assert [p.name for p in out.iterdir()] == [reference.name]  # the checkpoint is gone
    # model refits, injections and evaluations on both sides of the stop
    model = result["model"]
    assert [r["step"] for r in model["refits"]] == [50, 100, 150] and [e["step"] for e in result["evals"]] == [50, 100, 150]
    assert min(i["step"] for i in model["injections"]) < 75 < max(i["step"] for i in model["injections"])


@pytest.fixture(scope="module")
def sac_reference(tmp_path_factory):
    return run_job(**SAC_JOB, out_dir=tmp_path_factory.mktemp("whole"), checkpoint_freq=0)


def test_a_stopped_sac_job_resumes_when_the_command_runs_again(sac_reference, tmp_path, monkeypatch, capsys):
    out = tmp_path / "stopped"
    write = checkpoints.write_checkpoint

    def write_then_stop(*args, **kwargs):
        write(*args, **kwargs)
        raise Stopped

    with monkeypatch.context() as patch:
        patch.setattr(checkpoints, "write_checkpoint", write_then_stop)
        with pytest.raises(Stopped):
            run_job(**SAC_JOB, out_dir=out, checkpoint_freq=50)
    with pytest.raises(ValueError, match="eval_episodes=1 there, 2 here"):
        run_job(**{**SAC_JOB, "eval_episodes": 2}, out_dir=out)
    set_random_seed(123)  # the global generators of another process: the checkpoint's are set again
    driving_jobs.main(
        [
            *"run --algo sac --seeds 0 --steps 100 --params".split(),
            json.dumps(SAC_JOB["overrides"]),
            *"--eval-freq 50 --eval-episodes 1 --final-episodes 0 --out".split(),
            str(out),
            *"--checkpoint-freq 50 --save-agent".split(),
            str(tmp_path / "agents"),
        ]
    )
    name = job_name("sac", "uambrl/Urban-v0", 0, 100)
    assert f"{name}: resuming from its checkpoint at step 50" in capsys.readouterr().out.splitlines()
    assert without_timing(out / sac_reference.name) == without_timing(sac_reference)
    assert [p.name for p in out.iterdir()] == [sac_reference.name]
    agent = tmp_path / "agents" / f"{name}.zip"
    assert agent.is_file()  # a resumed agent saves as SB3's
    with zipfile.ZipFile(agent) as archive:  # the part timer's wrappers (which hold the model and D_E) stay out
        assert archive.getinfo("data").file_size < 1_000_000  # pickled, D_E alone would take megabytes
    assert SAC.load(agent).num_timesteps == 100


def test_checkpoints_leave_an_uninterrupted_job_as_it_was_and_a_half_written_one_is_ignored(sac_reference, tmp_path, monkeypatch):
    out = tmp_path / "out"
    half = checkpoint_folder(out / sac_reference.name).with_suffix(".checkpoint.tmp")
    half.mkdir(parents=True)
    (half / "job.json").write_text("{")  # cut off mid-write
    steps = []
    write = checkpoints.write_checkpoint
    monkeypatch.setattr(checkpoints, "write_checkpoint", lambda *args, **kwargs: (steps.append(args[2]), write(*args, **kwargs)))
    path = run_job(**SAC_JOB, out_dir=out, checkpoint_freq=30)
    assert steps == [30, 60, 90]
    assert json.loads(path.read_text())["cpu_s"]["checkpoints"] > 0 and "resumes" not in json.loads(path.read_text())
    assert without_timing(path) == without_timing(sac_reference)
    assert [p.name for p in out.iterdir()] == [sac_reference.name]
