"""The wheel carries what an installed package needs: a wheel built from the tree, installed on its own into a fresh
folder, imports from there and finds its YAML files (rl-zoo3's -conf reads them from the package)."""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import sb3_uambrl

REPO = Path(__file__).resolve().parents[1]


def test_the_wheel_installs_imports_and_carries_the_yaml_files(tmp_path):
    subprocess.run(
        # the installed setuptools builds it (pyproject.toml's backend); an isolated build would install another copy first
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(REPO),
            *"--no-deps --no-build-isolation -q -w".split(),
            str(tmp_path / "dist"),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp_path / "dist").glob("sb3_uambrl-*.whl")
    assert wheel.name.startswith(f"sb3_uambrl-{sb3_uambrl.__version__}-")  # setup.cfg reads the package's version
    names = zipfile.ZipFile(wheel).namelist()
    shipped = sorted(p.relative_to(REPO).as_posix() for p in (REPO / "sb3_uambrl" / "hyperparams").rglob("*.yml"))
    assert shipped and set(shipped) <= set(names)
    subprocess.run(
        [sys.executable, "-m", "pip", "install", str(wheel), "--no-deps", "-q", "--target", str(tmp_path / "site")],
        check=True,
        capture_output=True,
    )
    probe = (
        "import sb3_uambrl, sb3_uambrl.zoo as zoo; print(sb3_uambrl.__file__); "
        "print(zoo.hyperparams_file('uambrl_sac'), zoo.hyperparams_file('uambrl_sac', 'paper'))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe],
        check=True,
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin"},
    ).stdout.split()
    assert all(path.startswith(str(tmp_path / "site")) for path in out), out  # the wheel's files, not the tree's


def test_the_version_is_the_changelogs_newest_entry():
    newest = re.search(r"^## (\S+)", (REPO / "CHANGELOG.md").read_text(), flags=re.M)
    assert newest is not None and sb3_uambrl.__version__.startswith(newest.group(1))  # 0.2.0a0: 0.2.0 in development
