"""How much of a driving frame's one-step change can an image model predict? (not a test)

The image model's held-out pixel MSE on Urban-v0 stays at 0.0066-0.0080 over 20 refits
(``holdout_image_mse`` of the driving result files). This measures the references on real transitions
of a noisy scripted driver (the lane-changing :class:`~sb3_uambrl.envs.scripted_driver.ScriptedDriver`
plus Gaussian steering noise): per-pixel MSE (pixels in [0, 1]) of

* **no change**: the next frame predicted as the current one;
* **ego-motion warp**: the current frame warped by the ego's exact motion (the camera is the ego's,
  eq. (28)'s view: the static scene moves rigidly by the ego's displacement and heading change),
  bilinear, the ego's own pixels kept where they are; what a model that knew the ego's motion
  exactly and drew nothing else could reach;
* the same two on frames average-pooled by 2, 4 and 8 (coarser structure, less edge snapping);
* the no-change error in the image group's units of σ² (pixel MSE / the frames' mean per-pixel
  variance, as :class:`~sb3_uambrl.models.ImageEnsembleModel` scales it: the mean frame scores 1).

    python benchmarks/frame_change.py --env uambrl/Urban-v0 --steps 1500
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import gymnasium as gym
import numpy as np

import sb3_uambrl  # noqa: F401  (registers the driving ids)
from sb3_uambrl.envs.scripted_driver import ScriptedDriver
from sb3_uambrl.envs.semantic_view import GRAY, Camera

POOLS = (1, 2, 4, 8)


def warp_maps(before: Camera, after: Camera) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel of the frame seen by ``after``, where the same world point is in ``before``'s frame."""
    height, width = after.size
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float64)
    right, forward = (cols - after.anchor[0]) / after.scale, (after.anchor[1] - rows) / after.scale
    c, s = np.cos(after.heading), np.sin(after.heading)
    world_x = after.position[0] + forward * c - right * s
    world_y = after.position[1] + forward * s + right * c
    dx, dy = world_x - before.position[0], world_y - before.position[1]
    c0, s0 = np.cos(before.heading), np.sin(before.heading)
    map_x = before.anchor[0] + before.scale * (-dx * s0 + dy * c0)
    map_y = before.anchor[1] - before.scale * (dx * c0 + dy * s0)
    return map_x.astype(np.float32), map_y.astype(np.float32)


def pooled(frame: np.ndarray, k: int) -> np.ndarray:
    h, w = frame.shape
    return frame.reshape(h // k, k, w // k, k).mean(axis=(1, 3))


def measure(env_id: str, steps: int, noise: float, seed: int) -> dict:
    env = gym.make(env_id)
    scene = env.unwrapped
    driver, rng = ScriptedDriver(), np.random.default_rng(seed)
    size, scale = int(scene.config["image_size"]), float(scene.config["view_scale"])
    obs, _ = env.reset(seed=seed)
    driver.reset()
    camera = scene._camera(size, scale)
    sums = {f"{name}_pool{k}": 0.0 for name in ("no_change", "warp") for k in POOLS}
    frames = []
    n = 0
    for _ in range(steps):
        action = np.clip(np.asarray(driver(scene), dtype=np.float64).reshape(1) + rng.normal(0.0, noise, 1), -1, 1)
        next_obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        next_camera = scene._camera(size, scale)
        frames.append(next_obs["image"][0].astype(np.float32).ravel() / 255)
        if not terminated:
            current, target = obs["image"][0].astype(np.float32) / 255, next_obs["image"][0].astype(np.float32) / 255
            warped = cv2.remap(current, *warp_maps(camera, next_camera), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            ego = current == GRAY["ego"] / 255  # the ego sits still in its own view
            warped[ego] = current[ego]
            for k in POOLS:
                sums[f"no_change_pool{k}"] += float(((pooled(current, k) - pooled(target, k)) ** 2).mean())
                sums[f"warp_pool{k}"] += float(((pooled(warped, k) - pooled(target, k)) ** 2).mean())
            n += 1
        obs, camera = next_obs, next_camera
        if terminated or truncated:
            obs, _ = env.reset()
            driver.reset()
            camera = scene._camera(size, scale)
    result = {
        "env": env_id,
        "steps": steps,
        "noise": noise,
        "seed": seed,
        "transitions": n,
        **{k: v / n for k, v in sums.items()},
    }
    result["frame_variance"] = float(np.stack(frames).var(axis=0).mean())
    result["no_change_image_group_units"] = result["no_change_pool1"] / result["frame_variance"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="uambrl/Urban-v0")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--noise", type=float, default=0.3, help="std of the Gaussian steering noise (action units)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    result = measure(args.env, args.steps, args.noise, args.seed)
    print(f"| {args.env} ({result['transitions']} continuing transitions) | pool 1 | pool 2 | pool 4 | pool 8 |")
    print("|---|---|---|---|---|")
    for name in ("no_change", "warp"):
        print(f"| {name} | " + " | ".join(f"{result[f'{name}_pool{k}']:.5f}" for k in POOLS) + " |")
    print(
        "| warp / no change | "
        + " | ".join(f"{result[f'warp_pool{k}'] / result[f'no_change_pool{k}']:.2f}" for k in POOLS)
        + " |"
    )
    print(f"no change in the image group's units of σ² (the mean frame: 1): {result['no_change_image_group_units']:.2f}")
    out = Path(args.out or f"benchmarks/results/frame_change_{args.env.split('/')[-1]}_s{args.seed}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
