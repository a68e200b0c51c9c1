"""The driving job runner: a job writes one complete result file, is never re-run, and the summary
table is built from result files alone."""

from __future__ import annotations

import inspect
import json
import math
import re
from pathlib import Path

import pytest
from stable_baselines3 import SAC

from sb3_uambrl import UAMBRLSAC
from sb3_uambrl.experiments import driving_jobs
from sb3_uambrl.experiments.driving_jobs import (
    bootstrap_ratio_interval,
    bootstrap_target_pass,
    job_name,
    learning_by_step,
    run_job,
    same_seed_ratio,
    summarize,
)
from sb3_uambrl.uambrl.arguments import (
    GROUP_DEFAULTS,
    RENAMED,
    check_model_fit,
    check_uncertainty,
    check_virtual_data,
    group_settings,
)

REPO = Path(__file__).resolve().parents[1]
#: the committed result files whose recorded settings must still run
RESULT_FOLDERS = (REPO / "benchmarks" / "results" / "driving", REPO / "benchmarks" / "results" / "driving_crn")

SMOKE = {"learning_starts": 60, "buffer_size": 400, "batch_size": 16}
UAMBRL_SMOKE = {
    **SMOKE,
    "model_train_freq": 60,
    "model_fit_kwargs": {"max_gradient_steps": 2, "batch_size": 16},
    "n_rollouts": 8,
    "rollout_freq": 20,
    "model_buffer_size": 200,
    "uncertainty": "disagreement",
}


@pytest.fixture(scope="module")
def smoke_results(tmp_path_factory):
    out = tmp_path_factory.mktemp("driving")
    paths = {}
    for algo, params in (("sac", SMOKE), ("uambrl_sac", UAMBRL_SMOKE)):
        paths[algo] = run_job(
            algo, "uambrl/Urban-v0", 0, 150, out, overrides=params, eval_freq=75, eval_episodes=1, final_episodes=1
        )
    return out, paths


@pytest.mark.parametrize(
    "algo, params", [("mab_sac", {"n_rollouts": 2, "rollout_horizon": 2, "n_heads": 2}), ("mve_sac", {"mve_horizon": 2})]
)
def test_baseline_smoke_jobs_write_result_files(algo, params, tmp_path):
    smoke = {key: value for key, value in UAMBRL_SMOKE.items() if key not in ("n_rollouts", "rollout_freq", "uncertainty")}
    if algo == "mve_sac":
        smoke.pop("model_buffer_size")
    path = run_job(
        algo, "uambrl/Urban-v0", 0, 100, tmp_path, overrides={**smoke, **params}, eval_freq=0, eval_episodes=1, final_episodes=1
    )
    result = json.loads(path.read_text())
    assert result["job"]["algo"] == algo and result["model"]["refits"]
    assert result["cpu_s"]["model_fits"] > 0 and result["cpu_s"]["sac_updates"] > 0
    assert bool(result["model"]["injections"]) == (algo == "mab_sac")


def test_smoke_jobs_write_complete_result_files(smoke_results):
    _, paths = smoke_results
    for algo, path in paths.items():
        assert path.name == job_name(algo, "uambrl/Urban-v0", 0, 150) + ".json"
        result = json.loads(path.read_text())
        assert result["job"]["algo"] == algo and result["job"]["steps"] == 150
        episodes = result["episodes"]
        assert episodes and all(
            set(e) >= {"step", "length", "objective", "shaped", "success", "progress", "cars_passed"} for e in episodes
        )
        assert sum(e["length"] for e in episodes) <= 150 and episodes[-1]["step"] <= 150
        assert [e["step"] for e in result["evals"]] == [75, 150]
        final = result["final"]
        for env_id in driving_jobs.URBAN_TESTS:
            assert len(final[f"{env_id}|clean"]) == len(final[f"{env_id}|noise"]) == 1
        trace = final[driving_jobs.STRAIGHT]["trace"]
        assert len(trace["yaw_rate"]) == final[driving_jobs.STRAIGHT]["steps"] == len(trace["lateral_velocity"])
        assert result["cpu_s"]["train_total"] > result["cpu_s"]["sac_updates"] > 0
        assert result["hyperparams"]["gamma"] == 0.97  # the shipped YAML entry
        assert result["code"] == driving_jobs.code_version()  # the checkout's commit (None outside one)
        assert result["code"]["commit"] is None or re.fullmatch("[0-9a-f]{40}", result["code"]["commit"])
    uambrl = json.loads(paths["uambrl_sac"].read_text())
    model = uambrl["model"]
    assert model["refits"] and {"holdout_image_mse_no_change", "holdout_state_mse", "holdout_reward_mse", "sigma2"} <= set(
        model["refits"][0]
    )
    # the shipped YAML's model has no decoder: its virtual frames come from the predicted ego motion
    assert "holdout_image_mse" not in model["refits"][0] and uambrl["hyperparams"]["virtual_image"] == "ego_motion"
    assert model["injections"] and sum(model["injections"][0]["k_star_counts"]) == 8
    assert all(0 <= i["terminal"] <= i["stored"] == round(8 * i["mean_length"]) for i in model["injections"])
    assert json.loads(paths["sac"].read_text())["model"]["refits"] == []


def test_a_finished_job_is_not_run_again(smoke_results, monkeypatch):
    out, paths = smoke_results
    before = paths["sac"].read_bytes()

    def fail(*args, **kwargs):
        raise AssertionError("a job with a result file must not train")

    monkeypatch.setattr(driving_jobs, "make_training_env", fail)
    assert run_job("sac", "uambrl/Urban-v0", 0, 150, out, overrides=SMOKE) == paths["sac"]
    assert paths["sac"].read_bytes() == before


def test_the_command_line_prints_one_progress_line_per_evaluation(tmp_path, capsys):
    driving_jobs.main(
        [
            *"run --algo sac --seeds 0 --steps 100 --params".split(),
            json.dumps(SMOKE),
            *"--eval-freq 50 --eval-episodes 1 --final-episodes 1 --out".split(),
            str(tmp_path),
        ]
    )
    name = job_name("sac", "uambrl/Urban-v0", 0, 100)
    lines = capsys.readouterr().out.splitlines()
    progress = [line for line in lines if line.startswith(f"{name}: step")]
    assert [line.split(",")[0] for line in progress] == [f"{name}: step 50/100", f"{name}: step 100/100"]
    assert all("episodes, progress (last 10)" in line and "eval success" in line for line in progress)
    assert lines[-1] == f"{name}: wrote {tmp_path / (name + '.json')}"


def fixture_result(algo: str, seed: int, progress: list[float], tag: str = "", gradient_steps: int = 1) -> dict:
    episodes = [
        {
            "step": 100 * (i + 1),
            "length": 100,
            "objective": p,
            "shaped": 10 * p,
            "success": p >= 1.0,
            "crashed": p < 1.0,
            "progress": p,
            "cars_passed": 0,
        }
        for i, p in enumerate(progress)
    ]
    return {
        "job": {"algo": algo, "env_id": "uambrl/Urban-v0", "seed": seed, "steps": 100 * len(progress), "tag": tag},
        "train_freq": "TrainFreq(frequency=1, unit=<TrainFrequencyUnit.STEP: 'step'>)",
        "gradient_steps": gradient_steps,
        "episodes": episodes,
        "final": {"uambrl/Urban-v0|clean": [{"success": True}]},
        "cpu_s": {"train_total": 10.0, "sac_updates": 8.0}
        if algo == "sac"
        else {"train_total": 15.0, "sac_updates": 8.0, "model_fits": 4.0, "rollouts": 2.0},
    }


def test_the_training_env_follows_the_jobs_seed_not_the_process():
    """torch's generator starts from a random seed in every process; the job's seed must set the NGU networks."""
    import torch as th

    from sb3_uambrl.uambrl.virtual_novelty import find_novelty_wrapper

    wrappers = driving_jobs.algorithm_kwargs("uambrl_sac", "uambrl/Urban-v0", 0, None)[1]

    def novelty_networks(seed, process_seed):
        th.manual_seed(process_seed)  # stands for a fresh process
        novelty = find_novelty_wrapper(driving_jobs.make_training_env("uambrl/Urban-v0", wrappers, None, None, seed))
        return novelty.seed, th.cat([p.flatten() for p in novelty.target_net.parameters()])

    (seed_a, weights_a), (seed_b, weights_b) = novelty_networks(3, 11), novelty_networks(3, 12)
    assert seed_a == seed_b and th.equal(weights_a, weights_b)
    assert novelty_networks(4, 11)[0] != seed_a


def test_summarize_prints_the_ratio_table_from_files():
    slow = [0.1] * 30 + [0.5] * 10  # SAC: its last 10% of episodes (4) at 0.5
    fast = [0.1] * 5 + [0.5] * 35
    uambrl = fixture_result("uambrl_sac", 1, fast)
    uambrl["evals"] = [{"step": 2000, "success_rate": 0.0}, {"step": 4000, "success_rate": 2 / 3}]
    table = summarize([fixture_result("sac", 1, slow), uambrl], window=1)
    assert "progress 0.500" in table
    # SAC reaches 0.5 at episode 31, UA-MBRL at episode 6
    assert "| sac | 1 | 4000 | 40 | 31 (3100)" in table and "| uambrl_sac | 1 | 4000 | 40 | 6 (600)" in table
    assert "| never | 0.00 0.67 | 1.00 |" in table and "| never | – | 1.00 |" in table  # evaluations by step (SAC has none)
    assert f"median episodes ratio SAC/uambrl_sac: {31 / 6:.2f}" in table
    # the last line names the runs of the shipped YAML: none here, the fixture recorded no settings
    assert table.strip().endswith(
        "median episodes ratio SAC/UA-MBRL (driving YAML): no run of the shipped uambrl/Urban-v0 entry here"
    )
    recorded = driving_jobs.recorded_settings("uambrl_sac", "uambrl/Urban-v0", 1, None)
    shipped = {**uambrl, "hyperparams": recorded, "job": {**uambrl["job"], "overrides": {}}}
    table = summarize([fixture_result("sac", 1, slow), shipped], window=1)
    assert table.strip().endswith(
        f"median episodes ratio SAC/UA-MBRL (driving YAML, 1 seeds): {31 / 6:.2f} "
        f"({31 / 6:.2f}-{31 / 6:.2f}); env steps {3100 / 600:.2f} ({3100 / 600:.2f}-{3100 / 600:.2f})"
    )
    # one seed a side: the interval is the point; 1.05 x the level (0.525) is never reached
    assert (
        "| uambrl_sac | 1 | 5.17 | 5.17-5.17 | 1: 5.17 | 1.00 / 1.00 / 1.00 | 5.17 (1) | 5.17 / nan | 5.17 | 5.17-5.17 |" in table
        and "| 1.50 | 1.67 |" in table
    )  # CPU per step vs SAC; 15 / (15 - 4 - 2)  # noqa: E501 (a table row)
    # with seed counts: one row per side and count; one observed seed a side gives the point at any n
    counts = summarize([fixture_result("sac", 1, slow), uambrl], window=1, seed_counts=[3, 10])
    assert (
        "| uambrl_sac | 1 | 10 | 5.17-5.17 | 1.00 / 1.00 / 1.00 |" in counts
        and "| sac | 1 | 3 | 1.00-1.00 | 0.00 / 1.00 / 0.00 |" in counts
    )


def test_summarize_compares_only_at_matched_updates():
    """A side is measured against the baseline with the same budget, train_freq and gradient_steps."""
    sac, ua = [0.1] * 30 + [0.5] * 10, [0.1] * 5 + [0.5] * 35
    sac_gs2, ua_gs2 = [0.1] * 20 + [0.9] * 20, [0.1] * 10 + [0.9] * 30  # level 0.9 (up to round-off): episodes 21 and 11
    table = summarize(
        [
            fixture_result("sac", 1, sac),
            fixture_result("uambrl_sac", 1, ua),
            fixture_result("sac", 1, sac_gs2, "gs2", 2),
            fixture_result("uambrl_sac", 1, ua_gs2, "gs2", 2),
            fixture_result("uambrl_sac", 1, ua, "lonely", 3),
        ],
        window=1,
    )
    assert "4000 env steps, train_freq 1 step, gradient_steps 2" in table and "progress 0.900" in table
    assert f"median episodes ratio SAC/uambrl_sac-gs2: {21 / 11:.2f}" in table
    assert "uambrl_sac-lonely: no sac at 4000 env steps, train_freq 1 step, gradient_steps 3" in table
    # the untagged comparison comes last: the table ends with its line for the shipped YAML
    assert table.strip().endswith(
        "median episodes ratio SAC/UA-MBRL (driving YAML): no run of the shipped uambrl/Urban-v0 entry here"
    )


def test_curves_count_episodes_by_step_and_virtual_endings_per_bin():
    sac = fixture_result("sac", 1, [0.1] * 30 + [0.5] * 10)  # one episode per 100 steps, 4000 steps
    ua = fixture_result("uambrl_sac", 2, [0.2] * 40)
    ua["model"] = {
        "injections": [
            {"step": 500, "stored": 100, "terminal": 5, "mean_length": 1.0},
            {"step": 1500, "stored": 300, "terminal": 3, "mean_length": 3.0},
        ]
    }
    old = fixture_result("uambrl_sac", 3, [0.2] * 40)
    old["model"] = {"injections": [{"step": 500, "mean_length": 1.0}]}  # a file from before the record
    for episode in ua["episodes"][12:15]:  # episodes ending at steps 1,300-1,500
        episode["cars_passed"] = 2
    table = learning_by_step([ua, sac, old], [1000, 2000], window=5)
    rows = {line.split(" | ")[0]: line for line in table.splitlines() if line.startswith("| ")}
    assert rows["| sac s1"] == "| sac s1 | 10 / 0.10 | 20 / 0.10 | – | – | 0 of 10 | 0 of 10 |"
    assert rows["| uambrl_sac s2"] == "| uambrl_sac s2 | 10 / 0.20 | 20 / 0.20 | 100 / 0.050 | 300 / 0.010 | 0 of 10 | 3 of 10 |"
    assert rows["| uambrl_sac s3"] == "| uambrl_sac s3 | 10 / 0.20 | 20 / 0.20 | – / – | – | 0 of 10 | 0 of 10 |"


def test_the_same_seed_ratio_pairs_runs_by_seed():
    inf = float("inf")
    # seed 1: 100 / 50; seed 2: never against 40 (inf); seed 3: 90 / never (0); seed 4: neither (left out); seed 5: SAC only
    assert same_seed_ratio({1: 100.0, 2: inf, 3: 90.0, 4: inf, 5: 70.0}, {1: 50.0, 2: 40.0, 3: inf, 4: inf}) == (2.0, 3)
    ratio, pairs = same_seed_ratio({1: 100.0}, {2: 50.0})  # no seed in common
    assert math.isnan(ratio) and pairs == 0


def test_summarize_pairs_the_same_seed_ratio_by_seed_not_by_position():
    sac = [fixture_result("sac", 1, [0.1] * 30 + [0.5] * 10), fixture_result("sac", 2, [0.1] * 10 + [0.5] * 30)]
    ua = [fixture_result("uambrl_sac", 2, [0.1] * 4 + [0.5] * 36), fixture_result("uambrl_sac", 3, [0.5] * 40)]
    table = summarize(sac + ua, window=1)
    # only seed 2 is shared: SAC reaches the level (0.5) at episode 11, UA-MBRL at episode 5
    assert f"| {11 / 5:.2f} (1) |" in table
    # per seed against SAC's median of episodes 31 and 11 (21): 21 / 5 and 21 / 1
    assert f"| 2: {21 / 5:.2f}, 3: {21 / 1:.2f} |" in table
    never = summarize(sac + [fixture_result("uambrl_sac", 1, [0.1] * 40)], window=1)
    assert "| 1: never |" in never


def test_bootstrap_interval_of_the_episodes_ratio():
    assert bootstrap_ratio_interval([100.0] * 3, [50.0] * 3) == (2.0, 2.0)
    # a side whose resampled median is a seed that never got there has ratio 0
    low, high = bootstrap_ratio_interval([100.0, 100.0, 100.0], [50.0, 50.0, float("inf")])
    assert (low, high) == (0.0, 2.0)
    assert bootstrap_ratio_interval([float("inf")] * 3, [float("inf")] * 3) == (1.0, 1.0)  # neither gets there: a tie
    low, high = bootstrap_ratio_interval([90.0, 100.0, 110.0], [40.0, 50.0, 60.0])
    assert 90 / 60 <= low < 2.0 < high <= 110 / 40


def test_how_often_resampled_seeds_meet_both_targets():
    assert bootstrap_target_pass([10.0] * 3, [5.0] * 3) == (1.0, 1.0, 1.0)  # ratio 2 on every seed
    assert bootstrap_target_pass([10.0] * 3, [8.0] * 3) == (0.0, 1.0, 0.0)  # every seed ahead, the median 1.25
    # one seed of three slower than SAC: no such seed drawn in (2/3)^3 of the resamplings; the median is
    # that seed only where two or three of the three draws are it, 7/27 of them
    median_met, no_seed_below, both = bootstrap_target_pass([10.0] * 3, [5.0, 5.0, 20.0])
    assert median_met == pytest.approx(1 - 7 / 27, abs=0.02) and no_seed_below == pytest.approx(8 / 27, abs=0.02)
    assert both == no_seed_below  # with no slow seed drawn the median is 5: ratio 2
    # a seed that never reached the level fails both wherever it is drawn
    assert bootstrap_target_pass([10.0] * 3, [float("inf")] * 3) == (0.0, 0.0, 0.0)


def test_more_seeds_make_the_per_seed_target_harder_and_the_median_surer():
    """Drawing n seeds a side from the observed ones: "no seed below 1.0" holds with probability
    (share of the side's seeds no slower than the baseline's median)^n, the median target grows surer."""
    base, side = [10.0] * 3, [5.0, 5.0, 20.0]  # a third of the side's seeds slower than SAC
    for n in (3, 6, 12):
        median_met, no_seed_below, _ = bootstrap_target_pass(base, side, seeds=n, draws=20000)
        assert no_seed_below == pytest.approx((2 / 3) ** n, abs=0.01)
    assert bootstrap_target_pass(base, side, seeds=12)[0] > bootstrap_target_pass(base, side, seeds=3)[0]
    low, high = bootstrap_ratio_interval([90.0, 100.0, 110.0], [40.0, 50.0, 60.0], seeds=30)
    wide_low, wide_high = bootstrap_ratio_interval([90.0, 100.0, 110.0], [40.0, 50.0, 60.0])
    assert wide_low < low < 2.0 < high < wide_high
    with pytest.raises(ValueError, match="seeds"):
        bootstrap_target_pass(base, side, seeds=0)


def recorded_jobs() -> dict[tuple[str, str, str], dict]:
    """(algo, env_id, overrides as sorted JSON) -> the overrides, of every committed result file."""
    jobs = {}
    for folder in RESULT_FOLDERS:
        for path in sorted(folder.rglob("*.json")):
            result = json.loads(path.read_text())
            if not isinstance(result, dict) or "job" not in result:
                continue
            job = result["job"]
            if job["algo"] == "il":  # imitation runs record the imitation command's arguments, no algorithm settings
                continue
            overrides = job.get("overrides") or {}
            jobs.setdefault((job["algo"], job["env_id"], json.dumps(overrides, sort_keys=True)), overrides)
    return jobs


def constructor_arguments(cls: type) -> set[str]:
    """The named arguments of ``cls`` and its bases up to UAMBRLSAC or SAC (not ``**kwargs``, ``**renamed``)."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" in vars(klass):
            names |= {
                name
                for name, p in inspect.signature(klass.__init__).parameters.items()
                if p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
            }
        if klass in (UAMBRLSAC, SAC):
            break
    return names - {"self"}


def test_every_committed_results_settings_still_load():
    """The settings a result file records (0.1 names included) give arguments its algorithm takes, so the job
    runs again as it ran; checked on the signatures, without building the (slow) models."""
    jobs = recorded_jobs()
    assert len(jobs) > 10 and any(set(overrides) & set(RENAMED) for overrides in jobs.values())  # 0.1 names among them
    for (algo, env_id, _), overrides in jobs.items():
        kwargs, _ = driving_jobs.algorithm_kwargs(algo, env_id, 0, overrides)
        unknown = set(kwargs) - constructor_arguments(driving_jobs.ALGORITHMS[algo])
        assert not unknown, f"{algo} {overrides}: {sorted(unknown)} are not arguments"
        for group in GROUP_DEFAULTS:
            if group in kwargs:
                group_settings(group, kwargs[group])
        if issubclass(driving_jobs.ALGORITHMS[algo], UAMBRLSAC):
            check_model_fit(group_settings("model_fit_kwargs", kwargs.get("model_fit_kwargs")))
            check_uncertainty(
                kwargs.get("uncertainty", "calibrated"),
                group_settings("uncertainty_kwargs", kwargs.get("uncertainty_kwargs")),
                kwargs.get("rollout_horizon", "adaptive"),
            )
            check_virtual_data(group_settings("virtual_data_kwargs", kwargs.get("virtual_data_kwargs")))
        for name, value in overrides.items():  # a 0.1 name's value reached its new home
            if name in RENAMED:
                group, key = RENAMED[name]
                assert kwargs[group][key] == value, (algo, overrides, name)
        # recorded fit settings merge into the YAML entry's model_fit_kwargs key by key
        fit = {
            **(driving_jobs.yaml_hyperparams(algo, env_id).get("model_fit_kwargs") or {}),
            **{RENAMED[name][1]: value for name, value in overrides.items() if RENAMED.get(name, ("",))[0] == "model_fit_kwargs"},
        }
        assert kwargs.get("model_fit_kwargs", {}) == fit, (algo, overrides)
