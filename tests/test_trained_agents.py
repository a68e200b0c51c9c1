"""Trained agents in rl-zoo3's layout: the exporter writes what sb3-uambrl-enjoy and record-video load with no
training first, and the committed agents run that way in a fresh clone."""

from __future__ import annotations

import zipfile
from pathlib import Path

import gymnasium as gym
import pytest
from stable_baselines3 import SAC

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl import UAMBRLSAC, zoo
from sb3_uambrl.experiments.trained_agents import TRAINED_AGENTS, export_agent, run_folder

REPO = Path(__file__).resolve().parents[1]
ENV_ID = "uambrl/Urban-v0"


@pytest.mark.parametrize(
    "algo, cls, extra",
    [
        ("sac", SAC, {}),
        (
            "uambrl_sac",
            UAMBRLSAC,
            {
                "n_rollouts": 4,
                "rollout_freq": 10,
                "model_train_freq": 20,
                "ensemble_size": 2,
                "model_fit_kwargs": {"max_gradient_steps": 1},
                "model_buffer_size": 100,
            },
        ),
    ],
)
def test_an_exported_agent_loads_and_enjoy_runs_it(algo, cls, extra, tmp_path, monkeypatch, capsys):
    agent = cls(
        "CnnPolicy" if algo == "uambrl_sac" else "MultiInputPolicy",
        gym.make(ENV_ID),
        buffer_size=200,
        learning_starts=10,
        batch_size=4,
        seed=0,
        **extra,
    )
    agent.learn(30)
    agent.save(tmp_path / "agent")
    path = export_agent(tmp_path / "agent.zip", algo, ENV_ID, tmp_path / "agents", seed=0)
    assert path == run_folder(algo, ENV_ID, tmp_path / "agents") / "uambrl-Urban-v0.zip"
    assert path.stat().st_size < (tmp_path / "agent.zip").stat().st_size  # no Adam moments
    loaded = cls.load(path)
    for (name, a), b in zip(agent.policy.state_dict().items(), loaded.policy.state_dict().values()):
        assert (a == b).all(), name  # the weights, bit for bit
    monkeypatch.chdir(tmp_path)
    zoo.run(
        "enjoy",
        ["--algo", algo, "--env", ENV_ID, "-f", str(tmp_path / "agents"), "--no-render", "-n", "20", "--num-threads", "1"],
    )
    assert f"Loading {path}" in capsys.readouterr().out


#: the shipped run folders, found by their args.yml: each one's zip must be there too (a clone has what git tracks)
SHIPPED = sorted(args.parent.parent / f"{args.parent.name}.zip" for args in (REPO / TRAINED_AGENTS).glob("*/*_1/*/args.yml"))


def test_the_uambrl_and_sac_agents_ship():
    assert {path.parts[-3] for path in SHIPPED} == {"sac", "uambrl_sac"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.parts[-3])
def test_a_committed_agent_carries_the_shipped_entry(path):
    import yaml

    from sb3_uambrl.zoo import shipped_entry

    # config.yml is the entry at export time (env_kwargs: what the agent observes): after a change to the YAML entry,
    # retrain the agent with it and export it again
    saved = yaml.safe_load((path.parent / path.stem / "config.yml").read_text())
    assert saved == shipped_entry(path.parts[-3], ENV_ID), f"{path} was exported with another entry: retrain and export"


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.parts[-3])
def test_a_committed_agent_runs_in_enjoy(path, tmp_path, monkeypatch, capsys):
    algo = path.parts[-3]
    assert path.is_file(), f"{path} is not in the repository: commit it with its run folder"
    with zipfile.ZipFile(path) as archive:
        assert "policy.pth" in archive.namelist()
    assert path.stat().st_size < 20e6  # weights only
    monkeypatch.chdir(tmp_path)
    zoo.run(
        "enjoy",
        ["--algo", algo, "--env", ENV_ID, "-f", str(REPO / TRAINED_AGENTS), "--no-render", "-n", "50", "--num-threads", "1"],
    )
    assert "Loading" in capsys.readouterr().out


def test_a_record_video_clip_becomes_the_readme_gif(tmp_path):
    import imageio.v2 as imageio
    import numpy as np
    from PIL import Image

    from sb3_uambrl.experiments.trained_agents import video_to_gif

    video = tmp_path / "clip.mp4"
    with imageio.get_writer(video, fps=20) as writer:
        for k in range(10):
            frame = np.zeros((64, 96, 3), np.uint8)
            frame[:, 8 * k : 8 * k + 8] = 255  # a bar moving right
            writer.append_data(frame)
    gif = video_to_gif(video, tmp_path / "clip.gif", every=2, width=48)
    with Image.open(gif) as image:
        assert image.n_frames == 5 and image.size == (48, 32)


def test_an_agent_that_observes_the_road_users_exports_the_env_it_reads(tmp_path, monkeypatch, capsys):
    import yaml

    agent = SAC("MultiInputPolicy", gym.make(ENV_ID, config={"road_users": 4}), buffer_size=50, learning_starts=10, seed=0)
    agent.learn(12)
    agent.save(tmp_path / "agent")
    path = export_agent(tmp_path / "agent.zip", "sac", ENV_ID, tmp_path / "agents")
    for name in ("config.yml", "args.yml"):  # enjoy reads the first, record_video the second
        saved = yaml.safe_load((path.parent / "uambrl-Urban-v0" / name).read_text())
        assert dict(saved)["env_kwargs"] == {"config": {"road_users": 4}}, name
    monkeypatch.chdir(tmp_path)
    zoo.run("enjoy", ["--algo", "sac", "--env", ENV_ID, "-f", str(tmp_path / "agents"), "--no-render", "-n", "10"])
    assert f"Loading {path}" in capsys.readouterr().out
