"""Trained agents in rl-baselines3-zoo's layout, so the command line runs them with no training first::

    python -m sb3_uambrl.experiments.trained_agents AGENT.zip --algo uambrl_sac --env uambrl/Urban-v0
    sb3-uambrl-enjoy --algo uambrl_sac --env uambrl/Urban-v0 -f rl-trained-agents --no-render -n 600
    sb3-uambrl-record-video --algo uambrl_sac --env uambrl/Urban-v0 -f rl-trained-agents -n 600
    python -m sb3_uambrl.experiments.trained_agents VIDEO.mp4 --gif docs/img/uambrl_urban.gif

An agent goes to ``rl-trained-agents/<algo>/<env>_<id>/<env>.zip`` (``<env>`` with ``/`` as ``-``, as
rl-zoo3 names it), beside ``<env>/config.yml`` (the shipped YAML entry it was trained with, which
``enjoy`` reads for the env wrapper) and ``<env>/args.yml``. The zip keeps the weights and drops
the optimisers' moment estimates (an ``enjoy`` or ``record-video`` run never takes a gradient step), so
``load`` reads it as any zip of the algorithm: UAMBRLSAC's still holds its ensemble.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, cast

import torch as th
import yaml

TRAINED_AGENTS = Path("rl-trained-agents")


def run_folder(algo: str, env_id: str, root: Path = TRAINED_AGENTS, exp_id: int = 1) -> Path:
    """``<root>/<algo>/<env>_<exp_id>``, as rl-zoo3's ``get_model_path`` looks for it."""
    return Path(root) / algo / f"{env_id.replace('/', '-')}_{exp_id}"


def export_agent(
    agent_zip: str | Path, algo: str, env_id: str, root: Path = TRAINED_AGENTS, exp_id: int = 1, seed: int = 0
) -> Path:
    """Write the agent of ``agent_zip`` (saved by ``save`` or ``driving_jobs run --save-agent``) in the zoo's layout.

    :param algo: the ``--algo`` it was trained as (rl-zoo3's, or one of :data:`sb3_uambrl.zoo.ALGORITHMS`)
    :param env_id: the env it was trained on; its shipped YAML entry becomes ``config.yml`` (a driving env's
        ``env_kwargs`` the observation the agent was trained on)
    :param seed: the training seed, recorded in ``args.yml``
    :return: the zip written
    """
    from rl_zoo3 import ALGOS

    from sb3_uambrl.envs.driving_env import observation_config
    from sb3_uambrl.experiments.vector_tasks import is_driving
    from sb3_uambrl.zoo import register, shipped_entry

    register()  # rl-zoo3's algorithms and this project's, as --algo names them
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; expected one of {sorted(ALGOS)}")
    model = ALGOS[algo].load(agent_zip, device="cpu")
    for name in model._get_torch_save_params()[0]:
        target = model
        for part in name.split("."):
            target = getattr(target, part)
        if isinstance(target, th.optim.Optimizer):
            target.state.clear()  # Adam's moments: twice the weights, read by no evaluation
    folder = run_folder(algo, env_id, root, exp_id)
    env_name = env_id.replace("/", "-")
    (folder / env_name).mkdir(parents=True, exist_ok=True)
    path = folder / f"{env_name}.zip"
    model.save(path)
    entry = shipped_entry(algo, env_id)
    env_kwargs = entry.pop("env_kwargs", None)
    if is_driving(env_id):  # the observation the agent reads (road users or not), whatever the YAML says now
        observed = observation_config(model.observation_space)
        env_kwargs = {"config": observed} if observed else None
    entry.update({"env_kwargs": env_kwargs} if env_kwargs else {})
    (folder / env_name / "config.yml").write_text(yaml.safe_dump(entry, sort_keys=True))
    # enjoy reads config.yml's env_kwargs, record_video args.yml's
    args = {"algo": algo, "env": env_id, "env_kwargs": env_kwargs, "seed": seed}
    (folder / env_name / "args.yml").write_text(yaml.safe_dump(args))
    return path


def video_to_gif(video: str | Path, gif: str | Path, every: int = 4, width: int = 256) -> Path:
    """A GIF of every ``every``-th frame of a ``record-video`` MP4, ``width`` pixels wide (the README's clip)."""
    import imageio.v2 as imageio
    from PIL import Image

    # cast: imageio's stub gives the reader no get_meta_data() and no iteration
    with cast(Any, imageio.get_reader(video)) as reader:  # imageio-ffmpeg, which moviepy (record-video's writer) brings
        fps = float(reader.get_meta_data().get("fps", 20.0))
        frames = [Image.fromarray(frame) for index, frame in enumerate(reader) if index % every == 0]
    if not frames:
        raise ValueError(f"{video} holds no frame")
    height = round(frames[0].height * width / frames[0].width)
    frames = [frame.resize((width, height)) for frame in frames]
    frames[0].save(gif, save_all=True, append_images=frames[1:], duration=round(1000 * every / fps), loop=0, optimize=True)
    return Path(gif)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("agent", type=Path, help="the agent's zip (with --gif: a record-video MP4)")
    parser.add_argument("--algo")
    parser.add_argument("--env")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", type=Path, default=TRAINED_AGENTS)
    parser.add_argument("--gif", type=Path, default=None, help="write this GIF of the MP4 instead")
    args = parser.parse_args(argv)
    if args.gif is not None:
        print(video_to_gif(args.agent, args.gif))
        return
    if not (args.algo and args.env):
        parser.error("--algo and --env name the agent's algorithm and env")
    path = export_agent(args.agent, args.algo, args.env, args.root, seed=args.seed)
    print(f"{path} ({path.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
