"""rl-zoo3 integration: register this project's algorithms, then run rl-zoo3's own scripts.

rl-zoo3's ``--algo`` flag takes its choices from ``rl_zoo3.ALGOS`` when the parser is built, before
``--gym-packages`` is imported, so a plugin cannot add an algorithm through a flag. The entry points
here add :data:`ALGORITHMS` to that dict (the same object in ``rl_zoo3.train``, ``exp_manager``,
``enjoy`` and ``record_video``), add :data:`HYPERPARAMS_SAMPLERS` / :data:`HYPERPARAMS_CONVERTERS`
to rl-zoo3's optuna tables, and then call rl-zoo3's ``train()``, ``enjoy()`` or its
``record_video`` script unchanged, so every rl-zoo3 flag works.

Three defaults differ from plain rl-zoo3 (an explicit flag always wins):

* ``--algo`` defaults to ``uambrl_sac`` (rl-zoo3: ``ppo``);
* ``train`` defaults ``-conf`` to this package's ``hyperparams/<algo>.yml`` when it ships one
  (``uambrl_sac.yml``, ``sac.yml``), found next to this module in an editable and in a normal
  install; other algorithms keep rl-zoo3's own files. ``-conf NAME`` also accepts the name of a
  shipped configuration folder, e.g. ``-conf paper`` for ``hyperparams/paper/<algo>.yml``
  (the paper's Table III values);
* ``enjoy`` and ``record_video`` default ``-f`` to ``logs`` (rl-zoo3: ``rl-trained-agents``,
  which downloads from the Hugging Face hub, where this project's algorithms are not).

One rl-zoo3 behaviour is filled in: an entry's ``env_kwargs`` reach rl-zoo3's training env but neither its
evaluation env nor the run's ``args.yml``, which ``record_video`` reads (``ExperimentManager`` copies them only
where ``--env-kwargs`` is given), so ``train`` passes them as ``--env-kwargs`` when the command line sets no
``env_kwargs`` of its own (``--env-kwargs``, ``--eval-env-kwargs`` or ``-params env_kwargs:...``). The driving
entries' ``road_users`` change the observation, which every env an agent meets must match. A ``--env-kwargs``
replaces the entry's whole, as in rl-zoo3, and ``train`` names on stderr what of the entry's it drops.

Before rl-zoo3 parses the command line, :func:`check_command_line` reports what rl-zoo3 would report
badly, naming the option, key and value: a ``key:value`` of ``-params`` / ``--env-kwargs`` /
``--eval-env-kwargs`` that rl-zoo3's ``eval`` would reject (``k_base:nan``: numbers must be finite; a
string needs quotes, ``termination_fn:"'footprint_crash'"``), and an ``--env`` that no imported package
registers (with the close matches and this package's ids).

Adding a baseline is one line in :data:`ALGORITHMS` (plus one in :data:`HYPERPARAMS_SAMPLERS` and
:data:`HYPERPARAMS_CONVERTERS` if it should be tunable with ``-optimize``), and a
``hyperparams/<name>.yml``.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import importlib
import runpy
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_uambrl.baselines import MABSAC, MVESAC
from sb3_uambrl.hyperparams_opt import convert_uambrl_sac_params, sample_uambrl_sac_params
from sb3_uambrl.uambrl import UAMBRLSAC

#: rl-zoo3 ``--algo`` name -> algorithm class (baselines of Sec. VI go here, one line each)
ALGORITHMS: dict[str, type[BaseAlgorithm]] = {
    "uambrl_sac": UAMBRLSAC,
    "mve_sac": MVESAC,
    "mab_sac": MABSAC,
}

#: rl-zoo3 ``--algo`` name -> optuna sampler ``(trial, n_actions, n_envs, additional_args) -> kwargs``
HYPERPARAMS_SAMPLERS: dict[str, Callable[..., dict[str, Any]]] = {
    "uambrl_sac": sample_uambrl_sac_params,
}

#: rl-zoo3 ``--algo`` name -> converter of a stored trial's ``params`` to constructor arguments
HYPERPARAMS_CONVERTERS: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
    "uambrl_sac": convert_uambrl_sac_params,
}

#: the YAML files shipped with the package (``hyperparams/`` at the repository root links here)
HYPERPARAMS_DIR: Path = Path(__file__).resolve().parent / "hyperparams"

#: ``--algo`` used when the command line gives none
DEFAULT_ALGO = "uambrl_sac"
#: ``-f`` of ``enjoy`` / ``record_video`` when the command line gives none (``train``'s default too)
DEFAULT_LOG_FOLDER = "logs"

SCRIPTS = ("train", "enjoy", "record_video")


def register() -> None:
    """Add :data:`ALGORITHMS` and their optuna samplers/converters to rl-zoo3's tables (idempotent)."""
    from rl_zoo3 import hyperparams_opt as zoo_opt
    from rl_zoo3 import utils as zoo_utils

    zoo_utils.ALGOS.update(ALGORITHMS)
    zoo_opt.HYPERPARAMS_SAMPLER.update(HYPERPARAMS_SAMPLERS)
    zoo_opt.HYPERPARAMS_CONVERTER.update(HYPERPARAMS_CONVERTERS)


def hyperparams_file(algo: str, conf: str | None = None) -> Path | None:
    """The shipped YAML for ``algo``: ``hyperparams/<algo>.yml``, or ``hyperparams/<conf>/<algo>.yml``.

    :param algo: rl-zoo3 algorithm name
    :param conf: name of a shipped configuration folder (e.g. ``"paper"``), or None for the defaults
    :return: the file, or None when this package ships none for that algorithm / name
    """
    folder = HYPERPARAMS_DIR if conf is None else HYPERPARAMS_DIR / conf
    path = folder / f"{algo}.yml"
    return path if path.is_file() else None


def shipped_entry(algo: str, env_id: str, missing_ok: bool = False, conf: str | None = None) -> dict[str, Any]:
    """The entry of ``env_id`` in the shipped ``hyperparams/<algo>.yml`` (``conf``: ``hyperparams/<conf>/<algo>.yml``).

    A ``ValueError`` if the file is missing, or if the entry is (``missing_ok=True``: an empty dict instead).
    """
    path = hyperparams_file(algo, conf)
    if path is None:
        raise ValueError(f"no shipped hyperparameter file for {algo!r}")
    with open(path) as f:
        entries = yaml.safe_load(f)
    if env_id not in entries:
        if missing_ok:
            return {}
        raise ValueError(f"{path} has no entry for {env_id!r}; entries: {sorted(entries)}")
    return dict(entries[env_id])


def _preparse(argv: Sequence[str]) -> argparse.Namespace:
    # only the flags this module looks at; everything else is left to rl-zoo3's parser
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--algo", default=None)
    parser.add_argument("--env", default=None)
    parser.add_argument("--env-kwargs", dest="env_kwargs", nargs="+", default=None)
    parser.add_argument("--eval-env-kwargs", dest="eval_env_kwargs", nargs="+", default=None)
    parser.add_argument("-conf", "--conf-file", dest="conf_file", default=None)
    parser.add_argument("-f", "--log-folder", "--folder", dest="folder", default=None)
    parser.add_argument("-optimize", "--optimize-hyperparameters", dest="optimize", action="store_true")
    namespace, _unknown = parser.parse_known_args(list(argv))
    return namespace


def _replace_option(argv: list[str], names: Sequence[str], value: str) -> list[str]:
    out: list[str] = []
    skip = False
    for arg in argv:
        if skip:
            skip = False
            out.append(value)
        elif arg in names:
            skip = True
            out.append(arg)
        elif any(arg.startswith(f"{name}=") for name in names):
            out.append(f"{arg.split('=', 1)[0]}={value}")
        else:
            out.append(arg)
    return out


def prepare_argv(script: str, argv: Sequence[str]) -> list[str]:
    """Apply this project's defaults (module docstring) to an rl-zoo3 command line.

    :param script: ``"train"``, ``"enjoy"`` or ``"record_video"``
    :param argv: the arguments after the program name
    :return: the arguments to hand to rl-zoo3
    :raises SystemExit: ``-optimize`` for an algorithm without a registered sampler
    """
    if script not in SCRIPTS:
        raise ValueError(f"unknown rl-zoo3 script {script!r}, expected one of {SCRIPTS}")
    argv = list(argv)
    namespace = _preparse(argv)
    algo = namespace.algo
    if algo is None:
        algo = DEFAULT_ALGO
        argv = ["--algo", algo, *argv]
    if script == "train":
        if namespace.conf_file is None:
            default = hyperparams_file(algo)
            if default is not None:
                argv = [*argv, "-conf", str(default)]
        elif not Path(namespace.conf_file).exists():
            named = hyperparams_file(algo, namespace.conf_file)
            if named is not None:
                argv = _replace_option(argv, ("-conf", "--conf-file"), str(named))
        argv = [*argv, *_entry_env_kwargs(argv, namespace)]
        if namespace.optimize:
            from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER

            if algo not in HYPERPARAMS_SAMPLER and algo not in HYPERPARAMS_SAMPLERS:  # registered or not yet
                raise SystemExit(
                    f"-optimize: no optuna sampler registered for {algo!r} (see sb3_uambrl.zoo.HYPERPARAMS_SAMPLERS)"
                )
    elif namespace.folder is None:
        argv = [*argv, "-f", DEFAULT_LOG_FOLDER]
    return argv


def _entry_env_kwargs(argv: list[str], namespace: argparse.Namespace) -> list[str]:
    """``--env-kwargs`` with the ``-conf`` entry's ``env_kwargs`` where the command line sets none of its own.
    Where ``--env-kwargs`` is given, it replaces the entry's (rl-zoo3's rule): the entry's settings it drops are
    named on stderr."""
    if namespace.env is None:
        return []
    conf = _preparse(argv).conf_file
    if conf is None or not Path(conf).exists():
        return []
    with open(conf) as f:
        entry = (yaml.safe_load(f) or {}).get(namespace.env) or {}
    env_kwargs = entry.get("env_kwargs") if isinstance(entry, dict) else None
    if not env_kwargs:
        return []
    if namespace.env_kwargs is not None:
        _warn_dropped_env_kwargs(env_kwargs, namespace.env_kwargs)
    if (
        namespace.env_kwargs is not None
        or namespace.eval_env_kwargs is not None
        or any(arg.startswith("env_kwargs:") for arg in argv)
    ):
        return []
    return ["--env-kwargs", *(f"{key}:{value!r}" for key, value in env_kwargs.items())]


def _warn_dropped_env_kwargs(entry: dict[str, Any], items: Sequence[str]) -> None:
    """Name on stderr the entry's ``env_kwargs`` (and their ``config`` keys) that the command line's replace."""
    given: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition(":")
        try:
            given[key] = _store_dict_value(value)
        except Exception:
            given[key] = None  # check_command_line reports it
    dropped = []
    for key, value in entry.items():
        if key not in given:
            dropped.append(f"{key}={value!r}")
        elif isinstance(value, dict) and isinstance(given[key], dict):
            dropped += [f"{key}.{name}={setting!r}" for name, setting in value.items() if name not in given[key]]
    if dropped:
        boxes = any(name.startswith("config.road_users") or name.startswith("config=") for name in dropped)
        print(
            f"sb3-uambrl-train: --env-kwargs replaces the entry's env_kwargs (rl-zoo3's rule), which drops "
            f"{', '.join(dropped)}; add them to --env-kwargs to keep them"
            + (
                " (road_users are the boxes footprint_crash tests: without them it tests the start frame's pixels)"
                if boxes
                else ""
            ),
            file=sys.stderr,
        )


#: rl-zoo3's ``key:value`` options (its ``StoreDict``, which evaluates each value), per script
DICT_OPTIONS: dict[str, tuple[tuple[str, ...], ...]] = {
    "train": (("-params", "--hyperparams"), ("--env-kwargs",), ("--eval-env-kwargs",)),
    "enjoy": (("--env-kwargs",),),
    "record_video": (("--env-kwargs",),),
}
#: what a user may write for a number rl-zoo3 cannot evaluate
_NON_FINITE = {"nan", "+nan", "-nan", "inf", "+inf", "-inf", "infinity", "+infinity", "-infinity"}


def _preparse_checked(script: str, argv: Sequence[str]) -> argparse.Namespace:
    # the flags check_command_line reads, spelled as rl-zoo3 spells them
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--env", default="CartPole-v1")  # rl-zoo3's default
    if script != "record_video":  # rl-zoo3's record_video has no --gym-packages
        parser.add_argument("--gym-packages", dest="gym_packages", nargs="+", default=[])
    for names in DICT_OPTIONS[script]:
        parser.add_argument(*names, dest=names[-1].lstrip("-").replace("-", "_"), nargs="+", default=[])
    namespace, _unknown = parser.parse_known_args(list(argv))
    return namespace


def _store_dict_value(value: str) -> Any:
    """``value`` evaluated as rl-zoo3's ``StoreDict`` evaluates it, in the namespace it runs in (nn, th, gym, ...)."""
    from rl_zoo3 import utils as zoo_utils

    return eval(value, dict(vars(zoo_utils)))


def _check_dict_value(option: str, item: str) -> None:
    """Evaluate one ``key:value`` of ``option`` as rl-zoo3's ``StoreDict`` will, and say what is wrong if it fails."""
    key, colon, value = item.partition(":")
    if not colon:
        raise SystemExit(f"{option} {item}: expected key:value (e.g. {option} learning_rate:0.001)")
    try:
        ast.literal_eval(value)
        return
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        pass
    try:
        _store_dict_value(value)
    except Exception as error:
        if value.strip().lower() in _NON_FINITE:
            raise SystemExit(
                f"{option} {item}: numbers must be finite, and {key!r} got {value!r} (rl-zoo3 evaluates "
                "each value as Python, which has no nan or inf)"
            ) from None
        raise SystemExit(
            f"{option} {item}: rl-zoo3 evaluates each value as Python and cannot evaluate {value!r} of {key!r} "
            f"({type(error).__name__}: {error}); a string needs quotes inside the shell's: {key}:\"'{value}'\""
        ) from None


def _check_env_id(script: str, env_id: str, gym_packages: Sequence[str]) -> None:
    """Refuse an env id that is not registered, listing close ones (after the imports that register ids)."""
    import gymnasium as gym
    import rl_zoo3.import_envs  # noqa: F401  (the ids rl-zoo3 registers itself)

    for module in gym_packages:
        importlib.import_module(module)
    if env_id in gym.registry:
        return
    matches = difflib.get_close_matches(env_id, list(gym.registry), n=5, cutoff=0.6)
    same_name = [name for name in gym.registry if name.rpartition("/")[2] == env_id and name not in matches]
    matches = same_name + matches
    from sb3_uambrl.envs import ENV_IDS

    listed = f"close matches: {', '.join(map(repr, matches))}" if matches else "no close match"
    packages = " (an env of another package: --gym-packages <module that registers it>)" if script != "record_video" else ""
    raise SystemExit(
        f"--env {env_id!r} is not a registered gymnasium id; {listed}; this package's: {', '.join(map(repr, ENV_IDS))}{packages}"
    )


def check_command_line(script: str, argv: Sequence[str]) -> None:
    """Check what rl-zoo3 would report badly, before it parses: each ``key:value`` of its dict options
    (:data:`DICT_OPTIONS`) evaluates, and ``--env`` is a registered id (after importing ``--gym-packages``).

    :param script: ``"train"``, ``"enjoy"`` or ``"record_video"``
    :param argv: the arguments rl-zoo3 gets (after :func:`prepare_argv`)
    :raises SystemExit: with a message naming the option, the key and the value, or the env id
    """
    namespace = _preparse_checked(script, argv)
    for names in DICT_OPTIONS[script]:
        option = next((arg.split("=", 1)[0] for arg in argv if arg.split("=", 1)[0] in names), names[0])
        for item in getattr(namespace, names[-1].lstrip("-").replace("-", "_")):
            _check_dict_value(option, item)
    _check_env_id(script, str(namespace.env), getattr(namespace, "gym_packages", []))


def run(script: str, argv: Sequence[str] | None = None) -> None:
    """Register the algorithms, then run rl-zoo3's ``script`` on ``argv`` (default: ``sys.argv[1:]``).

    :param script: ``"train"``, ``"enjoy"`` or ``"record_video"``
    :param argv: command-line arguments, without the program name
    """
    register()
    args = prepare_argv(script, sys.argv[1:] if argv is None else argv)
    check_command_line(script, args)
    program = sys.argv[0] if sys.argv else f"sb3-uambrl-{script}"
    saved_argv = sys.argv
    sys.argv = [program, *args]
    try:
        if script == "train":
            from rl_zoo3.train import train

            train()
        elif script == "enjoy":
            from rl_zoo3.enjoy import enjoy

            enjoy()
        else:
            # rl-zoo3's record_video is a script (all of it under ``if __name__ == "__main__"``)
            runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=False)
    finally:
        sys.argv = saved_argv


def train_main() -> None:
    """Console script ``sb3-uambrl-train``: rl-zoo3's ``train`` with this project's algorithms."""
    run("train")


def enjoy_main() -> None:
    """Console script ``sb3-uambrl-enjoy``: rl-zoo3's ``enjoy`` with this project's algorithms."""
    run("enjoy")


def record_video_main() -> None:
    """Console script ``sb3-uambrl-record-video``: rl-zoo3's ``record_video`` with this project's algorithms."""
    run("record_video")


def main() -> None:
    """``python -m sb3_uambrl.zoo {train,enjoy,record_video} [rl-zoo3 arguments]``."""
    if len(sys.argv) < 2 or sys.argv[1] not in SCRIPTS:
        raise SystemExit(f"usage: python -m sb3_uambrl.zoo {{{','.join(SCRIPTS)}}} [rl-zoo3 arguments]")
    run(sys.argv[1], sys.argv[2:])


if __name__ == "__main__":
    main()
