"""Draw the pictures of docs/scenarios.md from the environments themselves.

Run from the repository root: ``python docs/img/make_pictures.py``. It writes, into ``docs/img/``,
one top-down layout per scenario (like Fig. 3: SC = surrounding cars, P = pedestrian walking
areas, EC = ego car, blue dotted line = a feasible trajectory driven by
:class:`~sb3_uambrl.envs.scripted_driver.ScriptedDriver`) and an example 64x64 semantic observation.
"""

from __future__ import annotations

import os

import cv2
import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.patches as mpatches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import sb3_uambrl  # noqa: E402,F401  (registers the ids)
from sb3_uambrl.envs import ENV_IDS, register_envs  # noqa: E402
from sb3_uambrl.envs.pedestrian import Pedestrian  # noqa: E402
from sb3_uambrl.envs.scripted_driver import ScriptedDriver  # noqa: E402

OUT = os.path.dirname(os.path.abspath(__file__))


def drive(env_id: str, seed: int) -> tuple[list[np.ndarray], dict, list]:
    env = gym.make(env_id)
    env.reset(seed=seed)
    u = env.unwrapped
    peds = [(p.x_range, p.y_range) for p in u.road.vehicles if isinstance(p, Pedestrian)]
    path = [u.vehicle.position.copy()]
    driver = ScriptedDriver()
    while True:
        _, _, term, trunc, info = env.step(driver(env))
        path.append(u.vehicle.position.copy())
        if term or trunc:
            break
    return path, info, peds


def layout_picture(env_id: str, filename: str, seed: int = 0) -> dict:
    env = gym.make(env_id)
    env.reset(seed=seed)
    u = env.unwrapped
    g = u.geometry
    c = u.config
    path, info, peds = drive(env_id, seed)
    fig, ax = plt.subplots(figsize=(12, 2.4))
    ax.add_patch(mpatches.Rectangle((0, g.y_left), g.length, g.y_right - g.y_left, color="0.45"))
    for y in (g.y_left, g.y_right):
        ax.plot([0, g.length], [y, y], color="gold", lw=2)
    for k in range(g.lanes_count - 1):
        ax.plot([0, g.length], [(k + 0.5) * g.lane_width] * 2, color="white", lw=1.5, ls=(0, (3, 4.5)))
    for (x0, x1), (y0, y1) in peds:
        ax.add_patch(mpatches.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="tab:red", ls="--"))
        ax.text(0.5 * (x0 + x1), y0 - 0.6, "P", color="tab:red", ha="center", va="bottom", weight="bold")
    for o in u.road.vehicles[1:]:
        if isinstance(o, Pedestrian):
            ax.add_patch(mpatches.Circle(o.position, 0.6, color="tab:red"))
        else:
            ax.add_patch(mpatches.Rectangle(o.position - [2.5, 1.0], 5, 2, color="tab:blue"))
            ax.annotate("", o.position + [8, 0], o.position + [3, 0],
                        arrowprops={"arrowstyle": "->", "color": "tab:blue"})
            ax.text(*o.position, "MC", color="white", ha="center", va="center", fontsize=7)
    for o in u.road.objects:
        ax.add_patch(mpatches.Rectangle(o.position - [2.5, 1.0], 5, 2, color="tab:blue"))
        ax.text(*o.position, "SC", color="white", ha="center", va="center", fontsize=7)
    ego = u.vehicle
    ax.add_patch(mpatches.Rectangle(ego.position - [2.5, 1.0], 5, 2, color="tab:green"))
    ax.text(*ego.position, "EC", color="white", ha="center", va="center", fontsize=7)
    p = np.array(path)
    ax.plot(p[:, 0], p[:, 1], color="deepskyblue", ls=":", lw=2)
    ax.axvline(c["x_tar"], color="k", ls="--")
    ax.text(c["x_tar"], g.y_left - 2.2, "x_tar", ha="center", va="top")
    ax.set_xlim(0, g.length)
    ax.set_ylim(g.y_right + 3.5, g.y_left - 3.5)  # highway-env y points right of the road: flip
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]  (driving direction →)")
    ax.set_yticks([])
    ax.set_title(f"{env_id}  (seed {seed}; dotted: scripted driver, success={info['success']})")
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, filename), dpi=110)
    plt.close(fig)
    return info


def observation_picture(filename: str) -> None:
    env = gym.make("uambrl/Urban-v0", render_mode="rgb_array")
    env.reset(seed=0)
    driver = ScriptedDriver()
    for _ in range(40):  # 2 s: the first stationary car is in view, ego changing lanes
        obs, *_ = env.step(driver(env))
    big = cv2.resize(obs["image"][0], (256, 256), interpolation=cv2.INTER_NEAREST)
    frame = cv2.resize(env.render(), (256, 256), interpolation=cv2.INTER_AREA)
    both = np.concatenate([np.repeat(big[..., None], 3, axis=2), np.full((256, 8, 3), 255, np.uint8), frame], 1)
    cv2.imwrite(os.path.join(OUT, filename), both[..., ::-1])


if __name__ == "__main__":
    register_envs()
    print("| env id | scripted-driver success (seeds 0-19) | picture seed |")
    print("|---|---|---|")
    for env_id in ENV_IDS:
        name = env_id.split("/")[1].split("-")[0].lower()
        results = [drive(env_id, seed)[1]["success"] for seed in range(20)]
        # picture: the first seed the scripted driver solves (Straight-v0 has no success: seed 0)
        seed = results.index(True) if any(results) else 0
        layout_picture(env_id, f"layout_{name}.png", seed=seed)
        print(f"| {env_id} | {sum(results)}/20 | {seed} |")
    observation_picture("observation_urban.png")
