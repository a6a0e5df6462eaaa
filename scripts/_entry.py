"""Run a command of :mod:`sreach_cli` from a source checkout (``python scripts/<name>.py``)."""

import importlib
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def run(name: str) -> int:
    """``sreach_cli.<name>.main()`` with the repository root importable; its exit status."""
    if ROOT not in sys.path:
        sys.path.insert(0, ROOT)
    return importlib.import_module(f"sreach_cli.{name}").main()
