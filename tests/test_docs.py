"""The documentation site builds with warnings as errors, and its API reference documents every public
class and function of the package."""

from __future__ import annotations

import importlib
import inspect
import pathlib
import pkgutil
import re
from warnings import catch_warnings, filterwarnings

import pytest

import sb3_uambrl

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def package_modules() -> list[str]:
    """Every module of sb3_uambrl but ``__main__`` ones (they run a command)."""
    return sorted(
        info.name for info in pkgutil.walk_packages(sb3_uambrl.__path__, "sb3_uambrl.") if not info.name.endswith("__main__")
    )


def public_names(module_name: str) -> list[str]:
    """The public classes and functions a module defines (not the ones it imports)."""
    module = importlib.import_module(module_name)
    return sorted(
        name
        for name, value in vars(module).items()
        if not name.startswith("_") and (inspect.isclass(value) or inspect.isfunction(value)) and value.__module__ == module_name
    )


@pytest.fixture(scope="module")
def built_site(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """``sphinx-build -W`` in this process: the package it documents is imported already."""
    from sphinx.cmd.build import build_main

    out = tmp_path_factory.mktemp("html")
    warnings = out.parent / "sphinx-warnings.txt"
    with catch_warnings():  # myst-parser's use of Sphinx APIs that Sphinx deprecates: theirs to change, not the site's
        filterwarnings("ignore", module=r"myst_parser\.")
        status = build_main(["-W", "--keep-going", "-E", "-q", "-w", str(warnings), "-b", "html", str(DOCS), str(out)])
    written = warnings.read_text()[-5000:] if warnings.exists() else ""
    assert status == 0, f"sphinx-build -W failed:\n{written or '(no warning written: Sphinx stopped on an error, printed above)'}"
    return out


def test_the_site_builds_with_warnings_as_errors(built_site: pathlib.Path) -> None:
    for page in (
        "index",
        "getting_started",
        "user_guide",
        "scenarios",
        "reward_shaping",
        "baselines",
        "cli",
        "paper_experiments",
        "results/cpu/results",
        "paper_choices",
        "benchmarks",
        "research/index",
        "api",
    ):
        assert (built_site / f"{page}.html").is_file(), page


def test_the_api_reference_lists_every_module() -> None:
    listed = set(re.findall(r"\.\. automodule:: (\S+)", (DOCS / "api.md").read_text()))
    missing = sorted(set(package_modules()) - listed)
    assert not missing, f"docs/api.md has no automodule for {missing}"


def test_every_public_class_and_function_is_in_the_api_reference(built_site: pathlib.Path) -> None:
    html = (built_site / "api.html").read_text()
    documented = set(re.findall(r'<dt class="sig sig-object py" id="([^"]+)"', html))
    missing = [
        f"{module}.{name}"
        for module in package_modules()
        for name in public_names(module)
        if f"{module}.{name}" not in documented
    ]
    assert not missing, f"not in the API reference: {missing}"
    for package in (
        "sb3_uambrl",
        "sb3_uambrl.models",
        "sb3_uambrl.uambrl",
        "sb3_uambrl.baselines",
        "sb3_uambrl.envs",
        "sb3_uambrl.wrappers",
    ):
        module = importlib.import_module(package)
        for name in module.__all__:  # each exported name under the module that defines it
            value = getattr(module, name)
            where = (
                f"{value.__module__}.{value.__qualname__}"
                if inspect.isclass(value) or inspect.isfunction(value)
                else f"{package}.{name}"
            )
            assert where in documented, f"{package}.{name}"  # data: documented (a #: comment) where it is defined


def test_the_user_guides_own_env_example_runs(capsys) -> None:
    text = (DOCS / "user_guide.md").read_text()
    section = text[text.index("## Your own env and model") :]
    block = section[section.index("```python") + len("```python") : section.index("```", section.index("```python") + 9)]
    namespace: dict = {}
    exec(compile(block, "docs/user_guide.md", "exec"), namespace)
    model = namespace["model"]
    assert model.num_timesteps == 400 and model.model_fits >= 3
    assert model.counts["virtual_transitions"] > 0 and model.model_buffer.size() == min(
        model.counts["virtual_transitions"], model.model_buffer_size
    )
    assert "virtual transitions made so far" in capsys.readouterr().out
