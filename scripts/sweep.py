#!/usr/bin/env python
"""``python scripts/sweep.py ARGS`` runs ``sreach-sweep ARGS`` (the code is :mod:`sreach_cli.sweep`)."""
from _entry import run

if __name__ == "__main__":
    raise SystemExit(run("sweep"))
