"""What ``UAMBRLSAC.load`` checks in a zip before SB3 reads it: that it exists and holds an ensemble, and
the settings of a zip saved by 0.1 (flat names) as 0.2's grouped dicts; and, while SB3 reads it, that the
networks its keyword arguments build fit the saved ones."""

from __future__ import annotations

import contextlib
import io
import json
import pathlib
import zipfile
from collections.abc import Iterator, Sequence
from typing import Any

from stable_baselines3.common.save_util import open_path

from sb3_uambrl.uambrl.arguments import RENAMED


def open_saved_zip(path: str | pathlib.Path | io.BufferedIOBase) -> io.BufferedIOBase:
    """SB3's ``open_path`` (``path``, else ``path.zip``), with a missing file reported as the user wrote it
    (SB3 names only the ``.zip`` it tried last: ``nope.zip.zip``)."""
    try:
        return open_path(path, "r", verbose=0, suffix="zip")
    except FileNotFoundError as error:
        tried = "" if str(path).endswith(".zip") else f" (nor {path}.zip)"
        raise FileNotFoundError(f"UAMBRLSAC.load: no such file: {path}{tried}") from error


def require_ensemble_in_zip(path: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """Refuse a zip without ``ensemble.pth`` (a plain SAC's) with a message that says how to go on,
    and a missing or unreadable file with a message that names it; return its saved attributes (SB3's
    ``data`` JSON, values as stored)."""
    file = open_saved_zip(path)
    position = file.tell() if isinstance(path, io.BufferedIOBase) else None
    try:
        with zipfile.ZipFile(file) as archive:
            names = archive.namelist()
            saved = json.loads(archive.read("data")) if "data" in names else {}
    except zipfile.BadZipFile as error:  # truncated (an interrupted save or copy) or not a zip at all
        raise ValueError(
            f"{getattr(file, 'name', path)} is not a readable zip file ({error}): it is truncated or was not written by save()"
        ) from error
    finally:
        if position is None:
            file.close()
        else:
            file.seek(position)
    if "ensemble.pth" not in names:
        raise ValueError(
            f"{path} was not saved by UAMBRLSAC: it has no environment-model ensemble (ensemble.pth; found "
            f"{sorted(n for n in names if n.endswith('.pth'))}). A SAC zip loads with SAC.load; to continue it "
            "with UA-MBRL, start a new UAMBRLSAC from its policy: sac = SAC.load(path); "
            "model = UAMBRLSAC(type(sac.policy), env, policy_kwargs=sac.policy_kwargs); "
            "model.policy.load_state_dict(sac.policy.state_dict())"
        )
    return saved


def legacy_grouped_arguments(saved: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The grouped dicts of a zip saved by 0.1 (flat attributes, no dicts), from its saved attribute values."""
    groups: dict[str, dict[str, Any]] = {}
    for name, (group, key) in RENAMED.items():
        if group != "model_kwargs" and group not in saved and isinstance(saved.get(name), (int, float, str, type(None))):
            groups.setdefault(group, {})[key] = saved[name]
    return groups


@contextlib.contextmanager
def networks_fit_the_saved_ones(path: Any, given: Sequence[str]) -> Iterator[None]:
    """Turn torch's size mismatch of ``load_state_dict`` into a ``ValueError`` naming the keyword arguments ``given``
    to ``load()``, one of which built networks of other shapes than the saved ones."""
    try:
        yield
    except RuntimeError as error:
        if "size mismatch" not in str(error) or not given:
            raise
        first = next(line for line in str(error).splitlines() if "size mismatch" in line)  # torch: one line a tensor
        raise ValueError(
            f"the networks saved in {path} do not fit the ones load() builds with {sorted(given)}: an argument that "
            "shapes the ensemble (termination_fn, whose carried_keys the ensemble neither reads nor predicts, "
            f"model_kwargs, ensemble_size, virtual_image) must keep its saved value; load without it. {first.strip()}"
        ) from error
