"""Packaging facts: licence file, typed packages, one version everywhere, console commands."""

from __future__ import annotations

import importlib
import importlib.metadata as md
import os

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
PACKAGES = ("sreach_gym", "safety_filters", "agents", "sreach_cli")
COMMANDS = ("sreach-demo", "sreach-train", "sreach-evaluate", "sreach-plot", "sreach-verify", "sreach-benchmark",
            "sreach-sweep")


def test_license_is_bsd3_as_declared():
    text = open(os.path.join(ROOT, "LICENSE")).read()
    assert text.startswith("BSD 3-Clause License")
    meta = md.metadata("sreach-gym")
    assert meta["License-Expression"] == "BSD-3-Clause"


@pytest.mark.parametrize("package", PACKAGES)
def test_every_package_is_typed(package):
    assert os.path.isfile(os.path.join(ROOT, package, "py.typed"))


@pytest.mark.parametrize("package", ("sreach_gym", "safety_filters", "agents", "sreach_cli"))
def test_package_versions_match_the_distribution(package):
    assert importlib.import_module(package).__version__ == md.version("sreach-gym")


def test_changelog_names_the_version():
    text = open(os.path.join(ROOT, "CHANGELOG.md")).read()
    assert f"## [{md.version('sreach-gym')}]" in text


def test_console_commands_are_declared():
    scripts = {ep.name: ep.value for ep in md.entry_points(group="console_scripts") if ep.name.startswith("sreach-")}
    assert set(COMMANDS) <= set(scripts)
    for name in COMMANDS:
        module, func = scripts[name].split(":")
        assert callable(getattr(importlib.import_module(module), func))


#: Import name of every dependency (pyproject.toml: dependencies and the dev / distributed
#: extras that ``make test`` installs). The tests use them unguarded — no importorskip, no
#: skipif — so a packaging regression fails here by name instead of skipping tests silently.
IMPORTS = {
    "numpy": "numpy", "scipy": "scipy", "cvxpy": "cvxpy", "clarabel": "clarabel", "highspy": "highspy", "numba": "numba",
    "scikit-learn": "sklearn", "gymnasium": "gymnasium", "stable-baselines3": "stable_baselines3",
    "torch": "torch", "pymunk": "pymunk", "matplotlib": "matplotlib", "tqdm": "tqdm",
    "tensorboard": "tensorboard", "moviepy": "moviepy", "pytest": "pytest", "hypothesis": "hypothesis",
    "ray": "ray", "dask": "dask.distributed",
    "sphinx": "sphinx", "pydata-sphinx-theme": "pydata_sphinx_theme", "myst-parser": "myst_parser",  # the docs extra
}


def test_every_declared_dependency_is_installed_and_importable():
    import re

    declared = set()
    for req in md.requires("sreach-gym") or ():
        name = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", req).group(1).lower()
        declared.add(name)
    assert declared == set(IMPORTS), (sorted(declared - set(IMPORTS)), sorted(set(IMPORTS) - declared))
    for dist, module in IMPORTS.items():
        assert md.version(dist)  # the distribution is installed
        importlib.import_module(module)
