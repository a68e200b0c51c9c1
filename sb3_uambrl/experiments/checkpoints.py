"""Checkpoints of a driving job: what a stopped job needs to go on from where it was, bit for bit.

A checkpoint is a folder beside the job's result file, ``<out>/<job name>.checkpoint/``, holding

* ``job.json``: the job's settings, the env step and the code version (read first: a resume with other
  settings is refused before anything is unpickled);
* ``state.pkl``: one cloudpickle of the job's state: the algorithm object as a whole (its ``__dict__``:
  policy, optimisers, ensemble and its normalisers, both buffers, the training VecEnv with its wrappers,
  the NGU networks and every NumPy/torch generator it holds, SB3's counters, ``_last_obs``,
  ``ep_info_buffer``, ...), the run's recorder callback, its other records, and the global random states
  of Python, NumPy and torch. One pickle keeps shared references shared (the optimisers' parameters are
  the policy's, the env a termination rule reads is the training env), which SB3's ``save`` and separate
  buffer files would not, and it needs no list of what each algorithm's ``_excluded_save_params`` leaves out.

A checkpoint is written into ``<name>.checkpoint.tmp/`` and renamed into place (the one before moved
aside to ``<name>.checkpoint.old/`` first and deleted after), so a stop at any moment leaves a whole
checkpoint: :func:`read_checkpoint` reads ``.checkpoint/``, else ``.checkpoint.old/`` (a stop between the
two renames), and never ``.tmp/``. The state is a pickle of this package's objects: it is read back by
the code that wrote it (a resume after a change of the classes may fail to load, or run the new code).
"""

from __future__ import annotations

import json
import os
import random
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import cloudpickle
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

CHECKPOINT_FORMAT = 1
#: what a callback refers to rather than holds (SB3 sets it again in ``learn``), with its value before then
CALLBACK_REFERENCES: dict[str, Any] = {"model": None, "locals": {}, "globals": {}, "parent": None}


def checkpoint_folder(result_path: str | os.PathLike) -> Path:
    """The checkpoint folder of the job whose result file is ``result_path``: ``<job name>.checkpoint``."""
    return Path(result_path).with_suffix(".checkpoint")


def _sibling(folder: Path, suffix: str) -> Path:
    return folder.with_name(folder.name + suffix)


def _normalized(value: Any) -> Any:
    """``value`` as JSON reads it back (tuples as lists, other objects as their repr)."""
    return json.loads(json.dumps(value, default=repr))


def _write_synced(path: Path, write: Callable[[Any], None], mode: str = "wb") -> None:
    with open(path, mode) as file:
        write(file)
        file.flush()
        os.fsync(file.fileno())


def write_checkpoint(
    folder: str | os.PathLike, settings: dict[str, Any], step: int, state: dict[str, Any], code: dict[str, Any] | None = None
) -> Path:
    """Write a checkpoint atomically (see the module docstring) and return its folder.

    :param folder: the checkpoint folder (:func:`checkpoint_folder`)
    :param settings: the job's settings; a resume must call with the same
    :param step: the env step it was taken at
    :param state: what the job restores from it (cloudpickled)
    :param code: the code version the job started from (for the record)
    """
    folder = Path(folder)
    tmp, old = _sibling(folder, ".tmp"), _sibling(folder, ".old")
    shutil.rmtree(tmp, ignore_errors=True)  # a write cut off before
    tmp.mkdir(parents=True)
    _write_synced(tmp / "state.pkl", lambda file: cloudpickle.dump(state, file, protocol=5))
    meta = {"format": CHECKPOINT_FORMAT, "step": int(step), "settings": _normalized(settings), "code": code}
    _write_synced(tmp / "job.json", lambda file: json.dump(meta, file, indent=1), "w")
    if folder.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(folder, old)
    os.replace(tmp, folder)
    shutil.rmtree(old, ignore_errors=True)
    return folder


def read_checkpoint(folder: str | os.PathLike, settings: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """The (``job.json`` record, state) of the job's checkpoint, or None where there is none.

    :raises ValueError: the checkpoint was written by a job with other ``settings`` (the mismatch named)
    """
    folder = Path(folder)
    for candidate in (folder, _sibling(folder, ".old")):  # .old: a stop between write_checkpoint's two renames
        if (candidate / "job.json").is_file() and (candidate / "state.pkl").is_file():
            break
    else:
        return None
    meta = json.loads((candidate / "job.json").read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"checkpoint {candidate} has format {meta.get('format')!r}, this code reads {CHECKPOINT_FORMAT}: "
            "remove the folder to start the job again"
        )
    saved, current = meta["settings"], _normalized(settings)
    differ = [
        f"{key}={saved.get(key)!r} there, {current.get(key)!r} here"
        for key in sorted(set(saved) | set(current))
        if saved.get(key) != current.get(key)
    ]
    if differ:
        raise ValueError(
            f"checkpoint {candidate} was written by the same job name with other settings ({'; '.join(differ)}): "
            "call with its settings to resume, or remove the folder to start the job again"
        )
    with open(candidate / "state.pkl", "rb") as file:
        state = cloudpickle.load(file)
    return meta, state


def remove_checkpoint(folder: str | os.PathLike) -> None:
    """Delete a job's checkpoint, with any ``.old`` or half-written ``.tmp`` folder beside it."""
    folder = Path(folder)
    for path in (folder, _sibling(folder, ".old"), _sibling(folder, ".tmp")):
        shutil.rmtree(path, ignore_errors=True)


def object_state(obj: Any, drop: Iterable[str] = ()) -> dict[str, Any]:
    """A shallow copy of ``obj.__dict__`` without the attributes ``drop`` names."""
    dropped = set(drop)
    return {key: value for key, value in vars(obj).items() if key not in dropped}


def restore_object(cls: type[object], state: dict[str, Any], **attributes: Any) -> Any:
    """An instance of ``cls`` with ``state`` (:func:`object_state`) and ``attributes`` as its ``__dict__``,
    built without calling ``__init__``."""
    obj = cls.__new__(cls)
    obj.__dict__.update({**attributes, **state})
    return obj


def random_states() -> dict[str, Any]:
    """The global generators' states: Python's ``random``, NumPy's legacy one, torch's (and CUDA's)."""
    states = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": th.get_rng_state()}
    if th.cuda.is_available():
        states["cuda"] = th.cuda.get_rng_state_all()
    return states


def set_random_states(states: dict[str, Any]) -> None:
    """Set the global generators to :func:`random_states`' record."""
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    th.set_rng_state(states["torch"])
    if "cuda" in states and th.cuda.is_available():
        th.cuda.set_rng_state_all(states["cuda"])


class Checkpointer(BaseCallback):
    """Calls ``save()`` every ``freq`` env steps, at the start of a rollout: there SB3 has stored the last
    step's transition, run the algorithm's ``_on_step`` (UA-MBRL's refits and rollouts) and trained on it,
    so no step is half done. None is written after the last step (``learn`` returns and the job writes its result).

    :param freq: env steps between checkpoints (0: none)
    :param save: writes the checkpoint
    :param resume: for a ``learn`` that continues a checkpoint: its global random states (``"random"``,
        :func:`random_states`) and the algorithm's ``action_noise`` (``"action_noise"``), set again at the
        start of training, after SB3's ``_setup_learn`` has reset the noise
    """

    def __init__(self, freq: int, save: Callable[[], None], resume: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.freq = int(freq)
        self.save = save
        self.resume = resume
        self._next = 0

    def _next_after(self, step: int) -> int:
        return (step // self.freq + 1) * self.freq if self.freq > 0 else -1

    def _on_training_start(self) -> None:
        self._next = self._next_after(self.model.num_timesteps)
        if self.resume is not None:
            self.model.action_noise = self.resume["action_noise"]
            set_random_states(self.resume["random"])
            self.resume = None

    def _on_rollout_start(self) -> None:
        if self._next > 0 and self.model.num_timesteps >= self._next:
            self.save()
            self._next = self._next_after(self.model.num_timesteps)

    def _on_step(self) -> bool:
        return True
