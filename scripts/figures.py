#!/usr/bin/env python
"""``python scripts/figures.py ARGS`` runs ``python -m sreach_cli.figures ARGS`` (the code is :mod:`sreach_cli.figures`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("figures"))
