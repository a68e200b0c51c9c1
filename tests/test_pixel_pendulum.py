"""benchmarks/pixel_pendulum.py: its sides are jobs of the one runner on Pendulum-v1 seen through its renders."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from benchmarks.pixel_pendulum import main, pixels
from sb3_uambrl.experiments.driving_jobs import load_results


def test_pixels_stack_the_newest_grayscale_render_last():
    env = pixels(gym.make("Pendulum-v1", render_mode="rgb_array"), size=64)
    assert env.observation_space.shape == (3, 64, 64) and env.observation_space.dtype == np.uint8
    first, _ = env.reset(seed=0)
    moved, *_ = env.step(np.array([2.0], dtype=np.float32))
    assert (moved[:2] == first[1:]).all() and not (moved[2] == first[2]).all()


def test_a_smoke_run_writes_one_runner_result_file_per_side(tmp_path, capsys):
    main([*"run --sizes 64 --seeds 0 --steps 210 --eval-freq 210 --eval-episodes 1 --out".split(), str(tmp_path)])
    results = {r["file"]: r for r in load_results(tmp_path)}
    assert sorted(results) == ["sac-pixels64_Pendulum-v1_s0_210.json", "uambrl_sac-pixels64_Pendulum-v1_s0_210.json"]
    assert all(r["job"]["env_config"] == {"render_mode": "rgb_array"} and len(r["episodes"]) == 1 for r in results.values())
    assert "| 64 | uambrl_sac | 0 |" in capsys.readouterr().out
