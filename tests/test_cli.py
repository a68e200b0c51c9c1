"""rl-zoo3 command line (sb3_uambrl.zoo): registration, YAML files, and runs of the scripts.

Each console script (train, enjoy, record-video, ``python -m sb3_uambrl.train``, two ``-optimize`` workers) runs once
as a subprocess; the other runs call :func:`sb3_uambrl.zoo.run`, what the scripts call, in this process, without an
interpreter's ~5 s start. The runs use budgets of 60 to 150 training steps, tiny buffers and one torch thread.
"""

from __future__ import annotations

import configparser
import inspect
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml
from stable_baselines3 import SAC

import sb3_uambrl
from sb3_uambrl import UAMBRLSAC, zoo
from sb3_uambrl.hyperparams_opt import convert_uambrl_sac_params, sample_uambrl_sac_params

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
DRIVING_IDS = ["uambrl/Urban-v0", "uambrl/UrbanShifted-v0", "uambrl/UrbanDense-v0", "uambrl/Straight-v0"]
REQUIRED_IDS = [*DRIVING_IDS, "Pendulum-v1", "Hopper-v5", "default"]
#: keys rl-zoo3 consumes itself instead of passing them to the algorithm's constructor
ZOO_KEYS = {"n_timesteps", "policy", "env_wrapper", "vec_env_wrapper", "normalize", "n_envs", "frame_stack",
            "env_kwargs", "callback", "monitor_kwargs", "noise_type", "noise_std"}  # fmt: skip


def named_parameters(function: Any) -> set[str]:
    """A signature's named parameters (not ``*args`` / ``**kwargs``: UAMBRLSAC's ``**renamed`` only refuses 0.1 names)."""
    return {
        name
        for name, p in inspect.signature(function).parameters.items()
        if p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    }


#: UAMBRLSAC's own constructor arguments (those SAC does not have)
UAMBRL_KEYS = named_parameters(UAMBRLSAC.__init__) - named_parameters(SAC.__init__)
THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
COMMON = ["--seed", "0", "--eval-freq", "-1", "--num-threads", "1"]
PENDULUM_TINY = ["-params", "buffer_size:500", "learning_starts:50", "batch_size:32", "policy_kwargs:dict(net_arch=[16,16])"]
UAMBRL_TINY = ["model_train_freq:100", "n_rollouts:20", "model_fit_kwargs:dict(batch_size=32)", "model_buffer_size:1000"]
URBAN_TINY = ["-params", "buffer_size:200", "learning_starts:40", "batch_size:16"]


def script(name: str) -> str:
    """Path of an installed console script (next to this interpreter, else on PATH)."""
    path = BIN / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    assert found is not None, f"console script {name} is not installed (pip install -e .)"
    return found


def run(command: list[str], cwd: Path, timeout: int = 600) -> str:
    """Run a command, fail the test with its output if it fails, return stdout + stderr."""
    result = subprocess.run(command, cwd=cwd, env={**os.environ, **THREADS}, capture_output=True, text=True, timeout=timeout)
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"{' '.join(command)} exited with {result.returncode}:\n{output[-6000:]}"
    return output


def run_here(script: str, args: list[str], cwd: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture) -> str:
    """Run ``sb3-uambrl-<script> args`` in this process from ``cwd``; return what it printed."""
    monkeypatch.chdir(cwd)
    capfd.readouterr()
    zoo.run(script, args)
    captured = capfd.readouterr()
    return captured.out + captured.err


def run_dir(log_folder: Path, algo: str, env_id: str, exp_id: int = 1) -> Path:
    """rl-zoo3's experiment folder ``<log>/<algo>/<env-name>_<id>``."""
    return log_folder / algo / f"{env_id.replace('/', '-')}_{exp_id}"


def load_yaml(path: Path) -> dict[str, Any]:
    with open(path) as f:
        return yaml.safe_load(f)


def load_saved(path: Path) -> dict[str, Any]:
    """rl-zoo3's ``args.yml`` / ``config.yml`` (OrderedDicts, read as rl-zoo3 reads them)."""
    with open(path) as f:
        return dict(yaml.load(f, Loader=yaml.UnsafeLoader))


# ----------------------------------------------------------------------------- registration / argv
def test_register_adds_algorithms_and_samplers_to_rl_zoo3() -> None:
    import rl_zoo3
    import rl_zoo3.enjoy
    import rl_zoo3.exp_manager
    import rl_zoo3.train
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    zoo.register()
    zoo.register()  # idempotent
    for module in (rl_zoo3, rl_zoo3.train, rl_zoo3.exp_manager, rl_zoo3.enjoy):
        assert module.ALGOS["uambrl_sac"] is UAMBRLSAC
    assert rl_zoo3.ALGOS["sac"] is SAC  # rl-zoo3's own algorithms stay
    for name, cls in zoo.ALGORITHMS.items():
        assert rl_zoo3.ALGOS[name] is cls
    for name in zoo.HYPERPARAMS_SAMPLERS:
        assert HYPERPARAMS_SAMPLER[name] is zoo.HYPERPARAMS_SAMPLERS[name]
        assert HYPERPARAMS_CONVERTER[name] is zoo.HYPERPARAMS_CONVERTERS[name]


def test_prepare_argv_defaults_algo_and_conf() -> None:
    argv = zoo.prepare_argv("train", ["--env", "Pendulum-v1"])
    assert argv[:2] == ["--algo", "uambrl_sac"]
    conf = Path(argv[argv.index("-conf") + 1])
    assert conf == zoo.HYPERPARAMS_DIR / "uambrl_sac.yml" and conf.is_file()
    assert Path(sb3_uambrl.__file__).resolve().parent in conf.parents

    argv = zoo.prepare_argv("train", ["--algo", "sac", "--env", "Pendulum-v1"])
    assert argv[argv.index("-conf") + 1] == str(zoo.HYPERPARAMS_DIR / "sac.yml")
    # an algorithm this package ships no YAML for keeps rl-zoo3's own file
    assert "-conf" not in zoo.prepare_argv("train", ["--algo", "ppo"])
    # an explicit file is kept, in both spellings
    assert zoo.prepare_argv("train", ["--algo", "sac", "-conf", "my.yml"]) == ["--algo", "sac", "-conf", "my.yml"]
    assert zoo.prepare_argv("train", ["--algo=sac", "--conf-file=my.yml"]) == ["--algo=sac", "--conf-file=my.yml"]


def test_prepare_argv_named_configuration() -> None:
    argv = zoo.prepare_argv("train", ["--algo", "uambrl_sac", "-conf", "paper", "--env", "uambrl/Urban-v0"])
    assert argv[argv.index("-conf") + 1] == str(zoo.HYPERPARAMS_DIR / "paper" / "uambrl_sac.yml")
    argv = zoo.prepare_argv("train", ["--algo", "sac", "--conf-file=paper"])
    assert argv[-1] == f"--conf-file={zoo.HYPERPARAMS_DIR / 'paper' / 'sac.yml'}"
    # not a shipped name: left to rl-zoo3 (a module name, say)
    assert zoo.prepare_argv("train", ["--algo", "sac", "-conf", "my_pkg.hyperparams"])[-1] == "my_pkg.hyperparams"


def test_prepare_argv_enjoy_folder_and_optimize_guard(monkeypatch) -> None:
    assert zoo.prepare_argv("enjoy", ["--env", "Pendulum-v1"]) == ["--algo", "uambrl_sac", "--env", "Pendulum-v1", "-f", "logs"]
    assert zoo.prepare_argv("record_video", ["--algo", "sac", "-f", "runs"]) == ["--algo", "sac", "-f", "runs"]
    assert zoo.prepare_argv("record_video", ["--env", "Pendulum-v1"])[-2:] == ["-f", "logs"]
    assert "-conf" not in zoo.prepare_argv("enjoy", ["--algo", "sac"])
    import rl_zoo3.hyperparams_opt

    unregistered = {k: v for k, v in rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER.items() if k not in zoo.HYPERPARAMS_SAMPLERS}
    monkeypatch.setattr(rl_zoo3.hyperparams_opt, "HYPERPARAMS_SAMPLER", unregistered)  # a fresh process, before register()
    assert "-optimize" in zoo.prepare_argv("train", ["--env", "Pendulum-v1", "-optimize"])
    zoo.register()
    with pytest.raises(SystemExit, match="no optuna sampler"):
        zoo.prepare_argv("train", ["--algo", "crossq", "-optimize"])  # rl-zoo3 has no CrossQ sampler
    with pytest.raises(ValueError):
        zoo.prepare_argv("plot", [])


# ----------------------------------------------------------------------------- YAML files
def shipped_yaml() -> list[Path]:
    return sorted(zoo.HYPERPARAMS_DIR.rglob("*.yml"))


def test_yaml_files_are_package_data_and_the_root_folder_links_to_them() -> None:
    parser = configparser.ConfigParser()
    parser.read(REPO / "setup.cfg")
    patterns = [p.strip() for p in parser["options.package_data"]["sb3_uambrl"].splitlines() if p.strip()]
    package = Path(sb3_uambrl.__file__).resolve().parent
    covered = {path for pattern in patterns for path in package.glob(pattern)}
    assert shipped_yaml() and set(shipped_yaml()) <= covered
    root = REPO / "hyperparams"
    assert root.resolve() == zoo.HYPERPARAMS_DIR  # one copy: the root folder is the package's


@pytest.mark.parametrize("algo", ["uambrl_sac", "sac", "mve_sac", "mab_sac"])
def test_yaml_has_every_env_id_and_valid_constructor_keys(algo: str) -> None:
    cls = zoo.ALGORITHMS.get(algo, SAC)
    # a subclass that passes **kwargs on (MVESAC) accepts its bases' arguments too
    accepted = {name for klass in cls.__mro__ if "__init__" in vars(klass) for name in named_parameters(klass.__init__)} - {
        "self",
        "policy",
        "env",
    }
    for path in (zoo.hyperparams_file(algo), zoo.hyperparams_file(algo, "paper")):
        assert path is not None
        config = load_yaml(path)
        ids = REQUIRED_IDS if path.parent == zoo.HYPERPARAMS_DIR else [*DRIVING_IDS, "default"]
        for env_id in ids:
            entry = config[env_id]
            assert {"n_timesteps", "policy"} <= set(entry), (path, env_id)
            unknown = set(entry) - ZOO_KEYS - accepted
            assert not unknown, f"{path.name}[{env_id}]: {unknown} are not {cls.__name__} arguments"
        for env_id in DRIVING_IDS:
            assert config[env_id]["gamma"] == 0.97 and config[env_id]["batch_size"] == 64
            assert config[env_id]["tau"] == 0.005
            assert config[env_id]["ent_coef"] == 0.005  # Table III's alpha (kept by the measurement)
            if algo in ("uambrl_sac", "mve_sac", "mab_sac"):
                assert config[env_id]["policy"] == "CnnPolicy"


def test_sac_yaml_has_the_same_sac_settings_as_uambrl_sac() -> None:
    from rl_zoo3.utils import get_class_by_name

    for conf in (None, "paper"):
        uambrl, sac = (load_yaml(zoo.hyperparams_file(a, conf)) for a in ("uambrl_sac", "sac"))
        assert set(sac) == set(uambrl)
        for env_id, entry in uambrl.items():
            # on the driving ids SAC names by its class the policy UAMBRLSAC names "CnnPolicy"
            # and the env_kwargs whose road users only UA-MBRL's crash rule reads (SAC's policy never sees them)
            skip = UAMBRL_KEYS | ({"policy", "env_kwargs"} if env_id in DRIVING_IDS else set())
            expected = {k: v for k, v in entry.items() if k not in skip}
            assert {k: v for k, v in sac[env_id].items() if k not in skip} == expected, (conf, env_id)
            if env_id in DRIVING_IDS:
                assert entry["policy"] == "CnnPolicy"
                assert get_class_by_name(sac[env_id]["policy"]) is UAMBRLSAC.policy_aliases["CnnPolicy"]


#: keys of each baseline's YAML that uambrl_sac.yml does not have, and their Fig. 5 values on driving
BASELINE_KEYS = {
    "mve_sac": {"mve_horizon": 10},
    "mab_sac": {"rollout_horizon": 5, "n_rollouts": 4, "rollout_freq": 1, "model_buffer_size": 50000},
}


@pytest.mark.parametrize("algo", sorted(BASELINE_KEYS))
def test_baseline_yaml_is_uambrl_sac_without_the_dyna_keys(algo: str) -> None:
    dyna = {
        "n_rollouts",
        "rollout_freq",
        "model_buffer_size",
        "real_ratio",
        "k_base",
        "omega",
        "rollout_horizon",
        "rollout_start_window",
        "uncertainty",
    }
    grouped_dyna = {"uncertainty_kwargs": {"k_max", "threshold"}}  # entries of a grouped dict the baselines leave out

    def without_dyna(entry: dict[str, Any]) -> dict[str, Any]:
        kept = {k: v for k, v in entry.items() if k not in dyna}
        for group, keys in grouped_dyna.items():
            rest = {k: v for k, v in kept.pop(group, {}).items() if k not in keys}
            if rest:
                kept[group] = rest
        return kept

    for conf in (None, "paper"):
        uambrl, baseline = (load_yaml(zoo.hyperparams_file(a, conf)) for a in ("uambrl_sac", algo))
        assert set(baseline) == set(uambrl)
        for env_id, entry in uambrl.items():
            expected = without_dyna(entry)
            assert {k: v for k, v in baseline[env_id].items() if k not in BASELINE_KEYS[algo]} == expected, (conf, env_id)
            if env_id in DRIVING_IDS:
                assert {k: baseline[env_id][k] for k in BASELINE_KEYS[algo]} == BASELINE_KEYS[algo]


def test_paper_configuration_is_table_iii() -> None:
    table_iii = dict(batch_size=64, learning_rate=1e-4, ent_coef=0.005, gamma=0.97, tau=0.005, ensemble_size=5)  # fmt: skip
    model_iii = dict(batch_size=128, learning_rate=5e-4)  # model_fit_kwargs
    config = load_yaml(zoo.hyperparams_file("uambrl_sac", "paper"))
    for env_id in DRIVING_IDS:
        assert {k: config[env_id][k] for k in table_iii} == table_iii, env_id
        assert {k: config[env_id]["model_fit_kwargs"][k] for k in model_iii} == model_iii, env_id


def test_driving_env_wrapper_entries_build_the_shaped_reward() -> None:
    from rl_zoo3.utils import get_wrapper_class

    entry = dict(load_yaml(zoo.hyperparams_file("uambrl_sac"))["uambrl/Urban-v0"])
    wrap = get_wrapper_class(entry)
    assert wrap is not None
    env = wrap(gym.make("uambrl/Urban-v0"))
    try:
        env.reset(seed=0)
        _obs, reward, _terminated, _truncated, info = env.step(np.zeros(1, dtype=np.float32))
        for key in ("r_objective", "r_potential", "r_ngu", "r_total"):
            assert key in info
        assert info["r_ngu"] != 0.0 and reward == pytest.approx(info["r_total"])
    finally:
        env.close()


# ----------------------------------------------------------------------------- optuna sampler
def test_uambrl_sampler_samples_only_uambrl_knobs() -> None:
    params = dict(k_base=3.0, omega=10.0, real_ratio=0.2, rollouts_per_step=4, rollout_freq=10,
                  model_train_freq=250)  # fmt: skip
    sampled = sample_uambrl_sac_params(optuna.trial.FixedTrial(params), 1, 1, {})
    assert sampled["n_rollouts"] == 40 and "rollouts_per_step" not in sampled
    assert set(sampled) <= UAMBRL_KEYS  # no policy, policy_kwargs or SAC setting
    assert convert_uambrl_sac_params(params) == sampled
    model = UAMBRLSAC("MlpPolicy", "Pendulum-v1", buffer_size=100, **sampled)
    assert (model.k_base, model.n_rollouts, model.model_train_freq) == (3.0, 40, 250)
    # a 0.1 study's recorded model_epochs still converts, into model_fit_kwargs
    assert convert_uambrl_sac_params({**params, "model_epochs": 5}) == {**sampled, "model_fit_kwargs": {"epochs": 5}}


# ----------------------------------------------------------------------------- command-line checks
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_non_finite_number_is_named_with_its_key_before_rl_zoo3_evaluates_it(value, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=rf"-params k_base:{re.escape(value)}: .*numbers must be finite"):
        zoo.run("train", ["--env", "Pendulum-v1", "-params", "buffer_size:100", f"k_base:{value}"])


def test_a_bare_string_value_says_how_to_quote_it(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=r"--hyperparams termination_fn:footprint_crash: .*termination_fn:\"'footprint_crash'\""):
        zoo.run("train", ["--env", "uambrl/Urban-v0", "--hyperparams", "termination_fn:footprint_crash"])
    with pytest.raises(SystemExit, match=r"--env-kwargs g:ten: "):
        zoo.run("enjoy", ["--env", "Pendulum-v1", "--env-kwargs", "g:ten", "-f", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"--env-kwargs g: .*key:value"):
        zoo.run("record_video", ["--env", "Pendulum-v1", "--env-kwargs", "g", "-f", str(tmp_path)])


def test_values_rl_zoo3_evaluates_pass_the_check() -> None:
    zoo.check_command_line("train", ["--env", "Pendulum-v1", "-params", "k_base:5.0", "termination_fn:'footprint_crash'",
                                     "policy_kwargs:dict(net_arch=[16, 16], activation_fn=nn.ReLU)", "url:'http://x'",
                                     "--env-kwargs", "g:9.81"])  # fmt: skip


def test_an_unknown_env_id_lists_the_close_matches(tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=r"--env 'uambrl/Urbn-v0' is not a registered .*'uambrl/Urban-v0'"):
        zoo.run("train", ["--env", "uambrl/Urbn-v0"])
    with pytest.raises(SystemExit, match=r"--env 'Urban-v0' .*'uambrl/Urban-v0'"):
        zoo.run("enjoy", ["--env", "Urban-v0", "-f", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"--env 'Qwxzy-v9' .*no close match.*'uambrl/Urban-v0'"):
        zoo.run("record_video", ["--env=Qwxzy-v9", "-f", str(tmp_path)])


def test_env_ids_registered_by_gym_packages_pass_the_check(tmp_path, monkeypatch) -> None:
    (tmp_path / "my_tiny_envs.py").write_text(
        'import gymnasium as gym\ngym.register("MyTiny/Pendulum-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv")\n'
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        zoo.check_command_line("train", ["--env", "MyTiny/Pendulum-v0", "--gym-packages", "my_tiny_envs"])
    finally:
        gym.registry.pop("MyTiny/Pendulum-v0", None)
        sys.modules.pop("my_tiny_envs", None)
    zoo.check_command_line("train", [])  # rl-zoo3's default env, CartPole-v1


# ----------------------------------------------------------------------------- subprocess runs
@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def pendulum_uambrl(workdir: Path) -> Path:
    run([script("sb3-uambrl-train"), "--algo", "uambrl_sac", "--env", "Pendulum-v1", "-n", "150", *COMMON,
         *PENDULUM_TINY, *UAMBRL_TINY], workdir)  # fmt: skip
    return workdir / "logs"


def test_train_uambrl_sac_pendulum_writes_a_loadable_zip(pendulum_uambrl: Path) -> None:
    folder = run_dir(pendulum_uambrl, "uambrl_sac", "Pendulum-v1")
    model = UAMBRLSAC.load(folder / "Pendulum-v1.zip")
    assert model.num_timesteps == 150
    assert model.model_fits >= 1 and model.counts["virtual_transitions"] > 0
    assert model.lr_schedule(1.0) == pytest.approx(1e-3)  # from hyperparams/uambrl_sac.yml
    assert (model.buffer_size, model.n_rollouts, model.policy.net_arch) == (500, 20, [16, 16])  # from -params
    assert model.model_fit_kwargs == {"batch_size": 32} and model.model_batch_size == 32  # -params' dict(...)
    args = load_saved(folder / "Pendulum-v1" / "args.yml")
    assert Path(args["conf_file"]) == zoo.HYPERPARAMS_DIR / "uambrl_sac.yml"


def test_enjoy_and_record_video_on_the_trained_folder(pendulum_uambrl: Path, workdir: Path) -> None:
    output = run([script("sb3-uambrl-enjoy"), "--env", "Pendulum-v1", "--no-render", "-n", "210", "--num-threads", "1"], workdir)
    assert "Loading logs/uambrl_sac/Pendulum-v1_1/Pendulum-v1.zip" in output
    assert "Mean reward" in output  # one full 200-step episode was played
    run([script("sb3-uambrl-record-video"), "--algo", "uambrl_sac", "--env", "Pendulum-v1", "-n", "20",
         "-f", str(pendulum_uambrl), "--exp-id", "1"], workdir)  # fmt: skip
    videos = list((run_dir(pendulum_uambrl, "uambrl_sac", "Pendulum-v1") / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 0


def test_python_m_train_sac_pendulum(workdir: Path) -> None:
    log = workdir / "logs_sac"
    run([sys.executable, "-m", "sb3_uambrl.train", "--algo", "sac", "--env", "Pendulum-v1", "-n", "100",
         "-f", str(log), *COMMON, *PENDULUM_TINY], workdir)  # fmt: skip
    folder = run_dir(log, "sac", "Pendulum-v1")
    model = SAC.load(folder / "Pendulum-v1.zip")
    assert type(model) is SAC and model.num_timesteps == 100
    args = load_saved(folder / "Pendulum-v1" / "args.yml")
    assert Path(args["conf_file"]) == zoo.HYPERPARAMS_DIR / "sac.yml"


@pytest.mark.parametrize("algo", sorted(BASELINE_KEYS))
def test_train_baseline_pendulum_writes_a_loadable_zip(algo: str, workdir: Path, monkeypatch, capfd) -> None:
    log = workdir / f"logs_{algo}"
    run_here("train", ["--algo", algo, "--env", "Pendulum-v1", "-n", "100", "-f", str(log), *COMMON, *PENDULUM_TINY,
                       "model_train_freq:50", "model_fit_kwargs:dict(max_gradient_steps=2)", "ensemble_size:2"],
             workdir, monkeypatch, capfd)  # fmt: skip
    folder = run_dir(log, algo, "Pendulum-v1")
    model = zoo.ALGORITHMS[algo].load(folder / "Pendulum-v1.zip")
    assert type(model) is zoo.ALGORITHMS[algo] and model.num_timesteps == 100 and model.model_fits >= 1
    args = load_saved(folder / "Pendulum-v1" / "args.yml")
    assert Path(args["conf_file"]) == zoo.HYPERPARAMS_DIR / f"{algo}.yml"


def test_env_id_missing_from_yaml_runs_on_defaults(workdir: Path, monkeypatch, capfd) -> None:
    env_id = "MountainCarContinuous-v0"
    assert env_id not in load_yaml(zoo.hyperparams_file("uambrl_sac"))
    log = workdir / "logs_default"
    output = run_here("train", ["--env", env_id, "-n", "100", "-f", str(log), *COMMON], workdir, monkeypatch, capfd)
    assert "Using 'default' hyperparameters" in output
    model = UAMBRLSAC.load(run_dir(log, "uambrl_sac", env_id) / f"{env_id}.zip")
    defaults = {name: p.default for name, p in inspect.signature(UAMBRLSAC.__init__).parameters.items()}
    for name in ("buffer_size", "batch_size", "gamma", "n_rollouts", "model_train_freq", "k_base", "omega", "real_ratio"):
        assert getattr(model, name) == defaults[name], name


def test_optimize_two_workers_share_one_journal_study(workdir: Path) -> None:
    storage = workdir / "optuna" / "uambrl.log"
    command = [script("sb3-uambrl-train"), "--algo", "uambrl_sac", "--env", "Pendulum-v1", "-n", "100",
               "-optimize", "--n-trials", "1", "--n-evaluations", "1", "--eval-episodes", "1",
               "--sampler", "random", "--pruner", "none", "--no-optim-plots", "--num-threads", "1",
               "--storage", str(storage), "--study-name", "pendulum", "-uuid", "-f", str(workdir / "logs_opt"),
               *PENDULUM_TINY]  # fmt: skip
    env = {**os.environ, **THREADS}
    workers = [
        subprocess.Popen([*command, "--seed", str(seed), "--optimization-log-path", str(workdir / f"opt_{seed}")],
                         cwd=workdir, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for seed in (1, 2)
    ]  # fmt: skip
    for worker in workers:
        output, _ = worker.communicate(timeout=600)
        assert worker.returncode == 0, output[-6000:]

    study = optuna.load_study(
        study_name="pendulum",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 2
    sampler_keys = {"k_base", "omega", "real_ratio", "rollouts_per_step", "rollout_freq", "model_train_freq"}
    for trial in complete:
        assert set(trial.params) == sampler_keys and np.isfinite(trial.value)
    # each trial's model has the sampled UA-MBRL knobs and keeps the YAML's / -params' policy settings
    saved = sorted(workdir.glob("opt_*/trial_*/best_model.zip"))
    assert len(saved) == 2
    by_k_base = {round(t.params["k_base"], 9): t for t in complete}
    for path in saved:
        model = UAMBRLSAC.load(path)
        trial = by_k_base[round(model.k_base, 9)]
        assert model.n_rollouts == convert_uambrl_sac_params(trial.params)["n_rollouts"]
        assert model.policy.net_arch == [16, 16] and model.lr_schedule(1.0) == pytest.approx(1e-3)


@pytest.mark.parametrize("algo, cls", [("sac", SAC), ("uambrl_sac", UAMBRLSAC)])
def test_train_on_urban_writes_a_loadable_zip(algo: str, cls: type, workdir: Path, monkeypatch, capfd) -> None:
    log = workdir / f"logs_urban_{algo}"
    # -params replaces the YAML's whole model_fit_kwargs: its other entries are repeated
    extra = (
        [
            "model_train_freq:50",
            "n_rollouts:8",
            "model_fit_kwargs:dict(learning_rate=5e-4,batch_size=16,max_gradient_steps=5)",
            "model_buffer_size:200",
        ]
        if algo == "uambrl_sac"
        else []
    )
    run_here("train", ["--algo", algo, "--env", "uambrl/Urban-v0", "-n", "60", "-f", str(log), *COMMON, *URBAN_TINY, *extra],
             workdir, monkeypatch, capfd)  # fmt: skip
    folder = run_dir(log, algo, "uambrl/Urban-v0")
    model = cls.load(folder / "uambrl-Urban-v0.zip")
    assert type(model) is cls and model.num_timesteps == 60
    assert isinstance(model.observation_space, gym.spaces.Dict)
    assert type(model.policy) is UAMBRLSAC.policy_aliases["CnnPolicy"]  # the paper's networks on both sides
    assert (model.gamma, model.batch_size) == (0.97, 16)
    if algo == "uambrl_sac":
        assert (model.model_batch_size, model.model_max_gradient_steps) == (16, 5)
    config = load_saved(folder / "uambrl-Urban-v0" / "config.yml")
    assert config["env_wrapper"] == [{"sb3_uambrl.wrappers.make_shaped_env": {"gamma": 0.97}}]
    output = run_here("enjoy", ["--algo", algo, "--env", "uambrl/Urban-v0", "-f", str(log), "--no-render", "-n", "50",
                                "--num-threads", "1"], workdir, monkeypatch, capfd)  # fmt: skip
    assert "uambrl-Urban-v0.zip" in output


def test_shipped_entry_reads_one_entry_and_names_what_is_missing():
    entry = zoo.shipped_entry("uambrl_sac", "uambrl/Urban-v0")
    assert entry == dict(load_yaml(zoo.hyperparams_file("uambrl_sac"))["uambrl/Urban-v0"])
    with pytest.raises(ValueError, match=r"no entry for 'CartPole-v1'; entries: \[.*'uambrl/Urban-v0'"):
        zoo.shipped_entry("uambrl_sac", "CartPole-v1")
    assert zoo.shipped_entry("uambrl_sac", "CartPole-v1", missing_ok=True) == {}
    with pytest.raises(ValueError, match="no shipped hyperparameter file for 'no_such_algo'"):
        zoo.shipped_entry("no_such_algo", "CartPole-v1", missing_ok=True)  # a missing file is never ok


def test_train_passes_the_entrys_env_kwargs_to_every_env_rl_zoo_makes() -> None:
    # rl-zoo3 gives a YAML entry's env_kwargs to its training env only, and records none in args.yml (record_video's
    # source); the driving entries' road users change the observation, which every env must match
    argv = zoo.prepare_argv("train", ["--env", "uambrl/Urban-v0"])
    assert argv[argv.index("--env-kwargs") + 1 :] == ["config:{'road_users': 4}"]
    for given in (["--env-kwargs", "config:{}"], ["--eval-env-kwargs", "config:{}"], ["-params", "env_kwargs:{}"]):
        assert zoo.prepare_argv("train", ["--env", "uambrl/Urban-v0", *given]) == [
            "--algo",
            "uambrl_sac",
            "--env",
            "uambrl/Urban-v0",
            *given,
            "-conf",
            str(zoo.HYPERPARAMS_DIR / "uambrl_sac.yml"),
        ]  # the user's own
    assert "--env-kwargs" not in zoo.prepare_argv("train", ["--env", "Pendulum-v1"])  # no env_kwargs


def test_train_names_the_entrys_env_kwargs_that_a_command_lines_replace(capsys) -> None:
    for config in ("config:{'lanes': 3}", "config:dict(lanes=3)"):  # rl-zoo3 evaluates either
        zoo.prepare_argv("train", ["--env", "uambrl/Urban-v0", "--env-kwargs", config])
        assert "drops config.road_users=4" in capsys.readouterr().err  # rl-zoo3 replaces the entry's env_kwargs whole
    zoo.prepare_argv("train", ["--env", "uambrl/Urban-v0", "--env-kwargs", "config:{'lanes': 3, 'road_users': 4}"])
    zoo.prepare_argv("train", ["--env", "Pendulum-v1", "--env-kwargs", "g:9.81"])  # an entry without env_kwargs
    assert capsys.readouterr().err == ""
