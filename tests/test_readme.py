"""The README's code is pasteable: the API tour runs as one block, and "Bring your own system"
is ``examples/own_system.py`` verbatim (which tests/test_examples.py runs)."""

from __future__ import annotations

import os
import re
import warnings

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


def _section(title: str) -> str:
    """The text of the README section ``## title`` (up to the next ``## ``)."""
    text = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end != -1 else None]


def _python_block(title: str) -> str:
    blocks = re.findall(r"```python\n(.*?)```", _section(title), re.S)
    assert len(blocks) == 1, f"expected one python block in {title!r}, found {len(blocks)}"
    return blocks[0]


def test_the_api_tour_runs_as_pasted():
    """Every name the tour uses is defined in the tour; the comments' numbers hold."""
    code = _python_block("API tour")
    namespace: dict = {"__name__": "__readme__"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        exec(compile(code, "README.md: API tour", "exec"), namespace)
    r, row = namespace["r"], namespace["row"]
    assert round(r.probability, 4) == 0.8657 and r.is_lower_bound
    assert namespace["info"]["shield/reset_certificate"] == pytest.approx(0.8)
    assert namespace["r2"].probability == pytest.approx(0.9 * r.probability)
    assert namespace["s"].status == "ok" and row.episodes == 1000 and not row.guarantee_violated
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['shrnk'\]"):
        namespace["sreach_point"](namespace["prob"], namespace["x0"], method=namespace["my_method"], shrnk=0.5)


def test_bring_your_own_system_is_the_example_verbatim():
    code = _python_block("Bring your own system")
    example = open(os.path.join(ROOT, "examples", "own_system.py"), encoding="utf-8").read()
    marker = "# --- the README's \"Bring your own system\" block ---\n"
    assert example.split(marker, 1)[1] == code
