"""The MuJoCo job specs of the one runner: three sides per task, rl-zoo3's SAC settings on the zoo side, and a smoke
job of each side writes a complete result file (vector-task evaluations, no driving measures)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("mujoco", reason="gymnasium[mujoco] is in the [test] extra")

from sb3_uambrl.experiments import driving_jobs, mujoco_report  # noqa: E402
from sb3_uambrl.experiments.vector_tasks import MUJOCO_TASKS, mujoco_sides  # noqa: E402

#: the smoke size: a few hundred steps, tiny batches and model budgets; one-step rollouts, as eq. (18) gives a model
#: this untrained k* = 0
TINY = {"learning_starts": 100, "batch_size": 16, "buffer_size": 1000, "gradient_steps": 2}
TINY_MODEL = {
    "n_rollouts": 50,
    "rollout_freq": 50,
    "model_train_freq": 100,
    "model_buffer_size": 2000,
    "ensemble_size": 2,
    "model_fit_kwargs": {"max_gradient_steps": 2, "diagnostics_freq": 1},
    "model_kwargs": {"hidden_sizes": [32, 32]},
    "rollout_horizon": 1,
}


def test_the_zoo_side_is_rl_zoo3s_own_sac_entry_and_the_control_matches_uambrl_updates():
    import rl_zoo3

    zoo_yaml = yaml.safe_load((Path(rl_zoo3.__file__).parent / "hyperparams" / "sac.yml").read_text())
    for env_id in MUJOCO_TASKS:
        sides = {(algo, tag): overrides for algo, tag, overrides in mujoco_sides(env_id)}
        assert set(sides) == {("sac", "zoo"), ("sac", "matched"), ("uambrl_sac", "")}
        zoo_kwargs, _ = driving_jobs.algorithm_kwargs("sac", env_id, 0, sides["sac", "zoo"])
        published = zoo_yaml[env_id.replace("-v5", "-v4")]  # rl-zoo3 tunes the v4 tasks; v5 fixes bugs, same dynamics
        assert {k: v for k, v in zoo_kwargs.items() if k not in ("seed", "gradient_steps")} == {
            k: v for k, v in published.items() if k != "n_timesteps"
        }
        assert zoo_kwargs["gradient_steps"] == 1  # SB3's default, which rl-zoo3 keeps
        control, _ = driving_jobs.algorithm_kwargs("sac", env_id, 0, sides["sac", "matched"])
        uambrl, _ = driving_jobs.algorithm_kwargs("uambrl_sac", env_id, 0, None)
        assert control["gradient_steps"] == uambrl["gradient_steps"] > 1
        assert all(control[k] == uambrl[k] for k in control if k != "policy")


@pytest.mark.parametrize("env_id", MUJOCO_TASKS)
def test_a_smoke_job_of_each_side_writes_a_complete_result_file(env_id, tmp_path):
    episodes = 1 if env_id == "HalfCheetah-v5" else 2  # HalfCheetah's run 1,000 steps; Hopper's check the mean
    for algo, tag, overrides in mujoco_sides(env_id):
        tiny = {**overrides, **TINY, **(TINY_MODEL if algo == "uambrl_sac" else {})}
        path = driving_jobs.run_job(
            algo, env_id, 0, 200, tmp_path, tag, tiny, eval_freq=100, eval_episodes=episodes, checkpoint_freq=0
        )
        result = json.loads(path.read_text())
        assert [e["step"] for e in result["evals"]] == [100, 200]
        assert all(
            len(e["returns"]) == episodes and e["return_mean"] == pytest.approx(np.mean(e["returns"])) for e in result["evals"]
        )
        assert all({"step", "length", "return"} <= set(e) for e in result["episodes"])
        assert result["episodes"] or env_id == "HalfCheetah-v5"  # its episodes run 1,000 steps, past the smoke budget
        assert result["final"] == {} and result["cpu_s"]["train_total"] > 0
        if algo == "uambrl_sac":
            assert result["model"]["refits"] and result["model"]["injections"]
            assert sum(i["stored"] for i in result["model"]["injections"]) > 0
        assert set(result["cpu_s"]) >= {"train_total", "sac_updates"}
    page = mujoco_report.write_page(tmp_path, tmp_path / "page")
    text = page.read_text()
    figure = f"{env_id.lower().replace('-', '_')}.png"
    assert f"## {env_id}" in text and f"]({figure})" in text and (tmp_path / "page" / figure).stat().st_size > 10_000
    rows = [line for line in text.splitlines() if line.startswith("| ") and "seeds |" not in line]
    assert [row.split(" | ")[0].lstrip("| ") for row in rows] == list(mujoco_report.SIDES.values())
    assert "median ratio SAC (rl-zoo3's settings) / UA-MBRL" in text


def _run(evals: list[tuple[int, float]], steps: int = 300) -> dict:
    return {"job": {"steps": steps}, "evals": [{"step": s, "return_mean": r} for s, r in evals]}


def test_steps_to_a_level_and_their_ratio():
    zoo = [_run([(100, 10.0), (200, 50.0), (300, 100.0)]), _run([(100, 20.0), (200, 60.0), (300, 80.0)])]
    level = float(np.mean([mujoco_report.final_return(r) for r in zoo]))
    assert level == 90.0
    assert [mujoco_report.steps_to_reach(r, level) for r in zoo] == [300.0, math.inf]
    ours = [_run([(100, 95.0), (200, 99.0), (300, 99.0)]), _run([(100, 0.0), (200, 91.0), (300, 99.0)]), _run([(100, 0.0)] * 3)]
    # zoo's median steps: median(300, inf) = inf, so a seed that gets there has an infinite ratio and one that does not, NaN
    assert math.isinf(mujoco_report.steps_ratio(zoo, ours[:2], level))
    assert mujoco_report.steps_ratio(zoo[:1], ours, level) == 1.5  # 300 / [100, 200, inf] = [3, 1.5, 0]
    assert mujoco_report.mean_and_interval([math.nan]) == "-" and mujoco_report.mean_and_interval([5.0]) == "5"


def test_a_folder_without_mujoco_results_gives_a_page_that_says_so(tmp_path):
    page = mujoco_report.write_page(tmp_path / "none", tmp_path / "page")
    assert "No MuJoCo result file" in page.read_text()


def test_the_committed_mujoco_page_is_what_the_committed_files_give(tmp_path, monkeypatch):
    root = Path(__file__).resolve().parents[1]
    monkeypatch.chdir(root)  # the page names the folder as given
    page = mujoco_report.write_page("benchmarks/results/mujoco", tmp_path)
    assert page.read_text() == (root / "docs" / "results" / "mujoco" / "results.md").read_text(), (
        "redraw: python -m sb3_uambrl.experiments.mujoco_report"
    )


def test_the_mujoco_command_runs_each_side_of_each_seed_with_the_tasks_evaluation(monkeypatch):
    calls = []
    monkeypatch.setattr(driving_jobs, "_run_reported", lambda *args, **kwargs: calls.append((args, kwargs)))
    driving_jobs.main(["mujoco", "--env", "Hopper-v5", "--seeds", "1", "2", "--steps", "100"])
    sides = mujoco_sides("Hopper-v5")
    expected_kwargs = {"eval_freq": 5000, "eval_episodes": 10, "checkpoint_freq": 10_000}  # 10 episodes every 5k steps
    assert calls == [
        ((algo, "Hopper-v5", seed, 100, "benchmarks/results/mujoco", tag, overrides), expected_kwargs)
        for seed in (1, 2)
        for algo, tag, overrides in sides
    ]


def test_the_mujoco_command_runs_only_the_sides_it_is_given(monkeypatch):
    calls = []
    monkeypatch.setattr(driving_jobs, "_run_reported", lambda *args, **kwargs: calls.append(args))
    driving_jobs.main(["mujoco", "--env", "HalfCheetah-v5", "--seeds", "1", "--sides", "uambrl", "zoo"])
    out = "benchmarks/results/mujoco"
    assert calls == [  # in the sides' order
        ("sac", "HalfCheetah-v5", 1, 100_000, out, "zoo", {"learning_starts": 10_000, "gradient_steps": 1}),
        ("uambrl_sac", "HalfCheetah-v5", 1, 100_000, out, "", {}),
    ]
    with pytest.raises(SystemExit):
        driving_jobs.main(["mujoco", "--sides", "mbpo"])
    with pytest.raises(ValueError, match="no MuJoCo side"):
        mujoco_sides("Hopper-v5", ("zoo", "mbpo"))
