"""The README's Python example runs to its end as it stands, at the size it shows."""

from __future__ import annotations

import pathlib
import re

README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_one_python_example():
    assert len(python_blocks()) == 1


def test_the_readme_python_example_runs_and_stores_virtual_data(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # it saves uambrl_urban.zip in the working directory
    namespace: dict = {}
    exec(compile(python_blocks()[0], str(README), "exec"), namespace)
    model = namespace["model"]  # the CnnPolicy agent, loaded back from its zip
    assert type(model).__name__ == "UAMBRLSAC" and model.num_timesteps == 200
    assert model.counts["virtual_transitions"] > 0  # the smoke budget still stores virtual data
    assert (tmp_path / "uambrl_urban.zip").exists()


def test_ci_runs_the_readmes_test_command():
    commands = re.findall(r"```bash\n(.*?)\n```", README.read_text(), flags=re.S)
    test_command = next(command for command in commands if "pytest" in command)
    assert test_command in (README.parent / ".ci" / "run").read_text()
