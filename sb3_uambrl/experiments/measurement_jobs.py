"""Measurement jobs: a benchmark that measures without an RL run (offline crash-rule scores, ensemble throughput)
writes one result file in the runner's schema.

A measurement job is (name, settings, seed, tag) -> ``<out_dir>/<name>[-<tag>]_s<seed>.json``, holding ``job`` (the
name, tag, seed and settings), ``measurements`` (what the measuring function returned), ``cpu_s`` and ``wall_s`` of
the measurement, ``machine`` and ``code``, as a training job's file (:func:`~sb3_uambrl.experiments.driving_jobs.run_job`)
does; a job whose file exists is not run again. A measurement that rides along a training run is a training job's
``probe`` instead.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_uambrl.experiments.driving_jobs import FORMAT_VERSION, code_version, machine_record, write_result_file


def measurement_path(out_dir: str | os.PathLike, name: str, seed: int, tag: str = "") -> Path:
    """The result file of a measurement job."""
    return Path(out_dir) / f"{name}{'-' + tag if tag else ''}_s{seed}.json"


def run_measurement(
    name: str,
    measure: Callable[..., dict[str, Any]],
    settings: dict[str, Any],
    seed: int,
    out_dir: str | os.PathLike,
    tag: str = "",
    device: str = "cpu",
) -> Path:
    """Call ``measure(seed=seed, **settings)`` and write its result file; return the path (an existing file is kept).

    :param name: the measurement (the file name's stem)
    :param measure: returns the measurements, a JSON-able dict
    :param settings: its keyword arguments (JSON values), recorded in the job
    :param seed: its seed
    :param out_dir: folder of the result files
    :param tag: variant name (part of the file name)
    :param device: the torch device it ran on, as recorded
    """
    path = measurement_path(out_dir, name, seed, tag)
    if path.exists():
        return path
    code = code_version()
    started_wall, started_cpu = time.perf_counter(), time.process_time()
    measurements = measure(seed=seed, **settings)
    result = {
        "format": FORMAT_VERSION,
        "job": {"measurement": name, "tag": tag, "seed": seed, "settings": settings},
        "measurements": measurements,
        "cpu_s": {"total": time.process_time() - started_cpu},
        "wall_s": time.perf_counter() - started_wall,
        "machine": machine_record(device),
        "code": code,
    }
    return write_result_file(path, result)
