"""The documentation site builds warning-free, and its API reference covers the public API.

``make docs`` builds ``docs/`` with Sphinx (``-W``: every warning is an error); CI runs only
``make test``, so this test builds the same site into a temporary folder and checks that

* it built (``sphinx-build -W --keep-going -b html -j 1``; the warnings are in the message),
* every public name that the README's python blocks import from this project's packages
  (``from safety_filters.reach import sreach_point``, ``import sreach_gym``, ...) is an object
  of the built API reference (its ``objects.inv``), under the name the README imports it by,
* every name in the ``__all__`` of each package the reference covers (``API_PACKAGES`` in
  ``docs/conf.py``) is documented there too.

Sphinx, its theme and MyST come with the ``docs`` extra, which ``make test`` installs: a
missing one fails here by name (no skip).
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import os
import re
import subprocess
import sys
import time
import zlib

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
DOCS = os.path.join(ROOT, "docs")
OWN_PACKAGES = ("sreach_gym", "safety_filters", "agents", "sreach_cli")
#: import name of each requirement of the docs extra (pyproject.toml)
DOCS_MODULES = {"sphinx": "sphinx", "pydata-sphinx-theme": "pydata_sphinx_theme", "myst-parser": "myst_parser"}


def _readme_imports() -> list[str]:
    """Dotted names imported from this project's packages by the README's python blocks."""
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README.md has no python blocks"
    names: list[str] = []
    for block in blocks:
        for node in ast.walk(ast.parse(block)):
            if isinstance(node, ast.Import):
                names += [a.name for a in node.names if a.name.split(".")[0] in OWN_PACKAGES]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if node.module.split(".")[0] in OWN_PACKAGES:
                    names += [f"{node.module}.{a.name}" for a in node.names]
    return sorted(set(names))


def _api_packages() -> list[str]:
    """The keys of ``API_PACKAGES`` in docs/conf.py (read, not imported: conf.py writes pages)."""
    tree = ast.parse(open(os.path.join(DOCS, "conf.py"), encoding="utf-8").read())
    for node in tree.body:
        target = node.target if isinstance(node, ast.AnnAssign) else (node.targets[0] if isinstance(node, ast.Assign) else None)
        if isinstance(target, ast.Name) and target.id == "API_PACKAGES":
            return list(ast.literal_eval(node.value))
    raise AssertionError("docs/conf.py defines no API_PACKAGES")


def _inventory(path: str) -> dict[str, str]:
    """Python objects of a Sphinx ``objects.inv`` (format version 2): name → role."""
    with open(path, "rb") as fh:
        header = [fh.readline() for _ in range(4)]
        assert header[0].startswith(b"# Sphinx inventory version 2"), header[0]
        body = zlib.decompress(fh.read()).decode("utf-8")
    objects: dict[str, str] = {}
    for line in body.splitlines():
        match = re.match(r"(.+?)\s+(\S+):(\S+)\s+(-?\d+)\s+(\S*)\s+(.*)", line)
        if match and match.group(2) == "py":
            objects[match.group(1)] = match.group(3)
    return objects


@pytest.fixture(scope="module")
def built_site(tmp_path_factory):
    missing = [dist for dist, module in DOCS_MODULES.items() if importlib.util.find_spec(module) is None]
    if missing:
        pytest.fail(f"the docs extra is not installed (missing: {', '.join(missing)}): "
                    f"pip install -e '.[docs]' (make test installs .[dev,distributed,docs])", pytrace=False)
    out = tmp_path_factory.mktemp("docs")
    html, doctrees = out / "html", out / "doctrees"
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-j", "1", "-q",
           "-d", str(doctrees), DOCS, str(html)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "MPLBACKEND": "Agg"}, timeout=600)
    wall = time.perf_counter() - t0
    pages = sum(1 for folder, _, files in os.walk(html) for f in files
                if f.endswith(".html") and not os.path.relpath(folder, html).startswith("_"))
    report = f"{pages} HTML pages in {wall:.1f} s"
    print(f"\ndocs: {report} ({html})")
    assert proc.returncode == 0, (f"sphinx-build -W failed (exit {proc.returncode}; {report}):\n"
                                  f"{proc.stderr[-6000:]}\n{proc.stdout[-2000:]}")
    return html, pages, report


def test_the_site_builds_without_warnings(built_site):
    html, pages, report = built_site
    assert (html / "index.html").is_file(), report
    assert (html / "api" / "index.html").is_file(), report
    assert pages > 50, f"suspiciously few pages: {report}"


def test_every_name_the_readme_imports_is_in_the_api_reference(built_site):
    html, pages, report = built_site
    names = _readme_imports()
    # the README's blocks import from all three layers
    assert {"sreach_gym", "safety_filters.ShieldWrapper", "safety_filters.reach.sreach_point",
            "agents.evaluate_certified_safety", "sreach_gym.envs.ReachEnv"} <= set(names), names
    objects = _inventory(str(html / "objects.inv"))
    missing = [name for name in names if name not in objects]
    assert not missing, (f"README names missing from the API reference ({report}; "
                         f"{len(names)} names checked): {missing}")


def test_every_public_name_of_the_documented_packages_is_in_the_api_reference(built_site):
    html, pages, report = built_site
    objects = _inventory(str(html / "objects.inv"))
    missing = []
    for package in _api_packages():
        assert objects.get(package) == "module", f"{package} has no module entry ({report})"
        for name in getattr(importlib.import_module(package), "__all__", ()):
            if not name.startswith("_") and f"{package}.{name}" not in objects:
                missing.append(f"{package}.{name}")
    assert not missing, f"public names missing from the API reference ({report}): {missing}"
