#!/usr/bin/env python
"""``python scripts/plot.py ARGS`` runs ``sreach-plot ARGS`` (the code is :mod:`sreach_cli.plot`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("plot"))
